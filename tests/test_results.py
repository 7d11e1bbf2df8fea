"""Committed result pages are what their commands make of the committed data."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import REPO

RESULTS = REPO / "docs" / "results"
# The simulate runs of the original-versus-fixed ablation (analysis/sweeps/original.toml).
ORIGINAL_CSVS = [
    "original-laggy-in_place_contacts_restored.csv",
    "original-laggy-in_place_original.csv",
    "original-laggy-q2.csv",
    "original-laggy-shadow.csv",
    "original-noisy-in_place_contacts_restored.csv",
    "original-noisy-in_place_original.csv",
    "original-noisy-shadow.csv",
]


def test_cemp_sweep_page_is_regenerated_from_the_committed_runs(tmp_path):
    """analysis/cemp_sweep.py on the committed simulate CSVs and copilot manifests (the
    checkpoints are not in git) writes exactly the committed page, its command line aside."""
    page = RESULTS / "simulation-cemp.md"
    command = page.read_text().splitlines()[-1]
    csvs = [a for a in command.strip("`.").split() if a.endswith(".csv")]
    assert len(csvs) == 3
    out = tmp_path / "page.md"
    args = [sys.executable, "analysis/cemp_sweep.py", "--pilot", "noisy", "--out", str(out)]
    subprocess.run([*args, *csvs], cwd=REPO, check=True)
    assert out.read_text().splitlines()[:-1] == page.read_text().splitlines()[:-1]


def test_simulate_pages_are_rendered_from_their_csv_and_run_record():
    """Each committed `study-server simulate` page is, byte for byte, what the one renderer makes
    of its committed CSV and run record (the hand-written reading below it aside)."""
    from study_server.evaluation.simulation import run_path
    from study_server.evaluation.simulation_page import page_of

    csvs = sorted(
        p for p in [*RESULTS.glob("simulation*.csv"), *RESULTS.glob("original-*.csv")]
        if run_path(p).exists()
    )  # fmt: skip
    assert [p.name for p in csvs] == [
        *ORIGINAL_CSVS,
        "simulation-cemp0.01.csv",
        "simulation-cemp0.1.csv",
        "simulation.csv",
    ]
    for csv_path in csvs:
        committed = csv_path.with_suffix(".md").read_text(encoding="utf-8")
        rendered = page_of(csv_path)
        assert committed.startswith(rendered), csv_path.name
        rest = committed[len(rendered) :]
        assert rest == "" or rest.startswith("\n## Reading (hand-written"), csv_path.name


@pytest.mark.slow
def test_original_vs_fixed_page_is_regenerated_from_the_committed_runs(tmp_path):
    """analysis/original_vs_fixed.py with the committed page's own arguments, on the committed
    simulate runs and copilot manifests, writes that page byte for byte (its --out, and with it
    the command line, aside; the hand-written reading below the command is not generated)."""
    page = (RESULTS / "original-vs-fixed.md").read_text()
    head, _, rest = page.partition("\nMade by `")
    command, _, reading = rest.partition("`.\n")
    args = command.split()
    assert args[:2] == ["python", "analysis/original_vs_fixed.py"], command
    csvs = [a for a in args if a.endswith(".csv")]
    assert sorted(Path(c).name for c in csvs) == ORIGINAL_CSVS
    out = tmp_path / "original-vs-fixed.md"
    args[args.index("--out") + 1] = str(out)
    if "--manifests" not in args:
        args += ["--manifests", "docs/results/original-copilots"]
    subprocess.run([sys.executable, *args[1:]], cwd=REPO, check=True, stdout=subprocess.DEVNULL)
    assert out.read_text().partition("\nMade by `")[0] == head
    assert reading == "" or reading.startswith("\n## Reading (hand-written"), reading[:80]


@pytest.mark.slow
def test_pilots_alone_page_is_regenerated_by_its_command(tmp_path):
    """analysis/original_alone.py run again with the committed page's own arguments writes that
    page byte for byte, its --out aside (no training: 11 cells of pilots alone, about a minute
    on two workers, which leave the page as it is)."""
    page = RESULTS / "original-alone.md"
    command = page.read_text().splitlines()[-1]
    args = command.removeprefix("- Command: `").removesuffix("`").split()
    assert args[:2] == ["python", "analysis/original_alone.py"] and "--out" in args, command
    out = tmp_path / "original-alone.md"
    args[args.index("--out") + 1] = str(out)
    subprocess.run([sys.executable, *args[1:], "--workers", "2"], cwd=REPO, check=True,
                   stdout=subprocess.DEVNULL)  # fmt: skip
    assert out.read_text().splitlines()[:-1] == page.read_text().splitlines()[:-1]


def test_gridworld_page_quotes_the_papers_table_1():
    from study_server import paper

    with open(RESULTS / "gridworld.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        cell = paper.GRIDWORLD[r["scenario"]].get((r["assistant"], r["goal_set"]))
        want = ("", "") if cell is None else (str(cell.success_pct), str(cell.mean_steps))
        assert (r["paper_success_pct"], r["paper_mean_steps"]) == want, r
