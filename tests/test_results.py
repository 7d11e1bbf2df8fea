"""Committed result pages are what their commands make of the committed data."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import REPO

from study_server.provenance import sha256_file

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


def test_pilots_alone_page_is_its_command_rendered_and_three_of_its_cells_flown_again():
    """analysis/original_alone.py's page is a pure function of its cells' outcome counts: what it
    renders of the counts the committed page reports, with the page's own arguments, is that page
    byte for byte; and three of its 11 cells flown again (the switch that moves Laggy, the full
    pilot's epsilon under Laggy, Noisy clean: about 20 s of a core) end as the page says. The
    whole command, about a minute and a half of a core, is the page's last line."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("alone", REPO / "analysis/original_alone.py")
    alone = sys.modules["alone"] = importlib.util.module_from_spec(spec)  # for its dataclass
    spec.loader.exec_module(alone)
    text = (RESULTS / "original-alone.md").read_text()
    command = text.splitlines()[-1].removeprefix("- Command: `").removesuffix("`").split()
    assert command[:2] == ["python", "analysis/original_alone.py"], command
    args = alone.arguments(command[2:])
    counts = alone.counts_on_page(text)
    cells = alone.cells_of(args)
    assert sorted(counts) == sorted((c.pilot, c.mode) for c in cells)
    assert alone.page(counts, args, sha256_file(args.full_pilot)) == text
    again = [("laggy", "history_reset = false"), ("laggy", "full pilot epsilon = 0.02"),
             ("noisy", "clean")]  # fmt: skip
    for cell in (c for c in cells if (c.pilot, c.mode) in again):
        assert alone.run_cell(cell) == counts[cell.pilot, cell.mode], cell


def test_gridworld_page_quotes_the_papers_table_1():
    from study_server import paper

    with open(RESULTS / "gridworld.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        cell = paper.GRIDWORLD[r["scenario"]].get((r["assistant"], r["goal_set"]))
        want = ("", "") if cell is None else (str(cell.success_pct), str(cell.mean_steps))
        assert (r["paper_success_pct"], r["paper_mean_steps"]) == want, r
