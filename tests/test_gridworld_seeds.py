"""analysis/gridworld_seeds.py on real `study-server gridworld` runs: each row pools its seeds'
trials, with the Wilson interval of the pooled count, and bad inputs stop it with one line."""

from __future__ import annotations

import csv
import subprocess
import sys

import pytest
from helpers import REPO

from study_server.evaluation.stats import wilson

CLI = [sys.executable, "-m", "study_server.cli"]


def _run(tmp_path, seed: int, *extra: str):
    out = tmp_path / f"g{seed}{''.join(extra)}.csv"
    subprocess.run(
        [*CLI, "gridworld", "--trials", "3", "--seed", str(seed), "--scenarios", "corner",
         "--n-sequences", "50", "--out-md", str(out.with_suffix(".md")), "--out-csv", str(out),
         *extra],
        cwd=REPO, check=True, capture_output=True, timeout=600,
    )  # fmt: skip
    with open(out, newline="") as f:
        return out, list(csv.DictReader(f))


@pytest.mark.slow
def test_seeds_are_pooled_with_the_wilson_interval_of_the_pooled_count(tmp_path):
    (a, rows_a), (b, rows_b) = _run(tmp_path, 0), _run(tmp_path, 1)
    og, _ = _run(tmp_path, 0, "--original-goal-draw")
    page = tmp_path / "seeds.md"
    script = [sys.executable, "analysis/gridworld_seeds.py", "--out", str(page)]
    done = subprocess.run([*script, str(a), str(b), "--original-goal-draw", str(og)], cwd=REPO,
                          capture_output=True, text=True)  # fmt: skip
    assert done.returncode == 0, done.stderr
    text = page.read_text()
    ours = text.partition("## Goals drawn as the original")[0]
    for ra, rb in zip(rows_a, rows_b, strict=True):
        k = int(ra["successes"]) + int(rb["successes"])
        low, high = wilson(k, 6)
        cell = f"| {ra['assistant']} | {ra['goal_set']} | {100 * k / 6:.1f} ({low:.1f}-{high:.1f}) "
        per_seed = f"| {100 * int(ra['successes']) / 3:.0f}, {100 * int(rb['successes']) / 3:.0f} |"
        assert cell + per_seed in ours, cell
    assert "Seeds 0, 1;" in text and "`--original-goal-draw`" in text
    twice = subprocess.run([*script, str(a), str(a)], cwd=REPO, capture_output=True, text=True)
    assert twice.returncode == 1 and "the same seed twice" in twice.stderr.splitlines()[-1]


def test_the_committed_page_is_regenerated_by_its_command(tmp_path):
    """gridworld-seeds.md, its generated part, byte for byte from the committed CSVs (its --out
    aside; the hand-written reading below the command is not generated)."""
    page = (REPO / "docs/results/gridworld-seeds.md").read_text()
    head, _, rest = page.partition("\nMade by `")
    command, _, reading = rest.partition("`.\n")
    args = command.split()
    assert args[:2] == ["python", "analysis/gridworld_seeds.py"], command
    out = tmp_path / "gridworld-seeds.md"
    args[args.index("--out") + 1] = str(out)
    subprocess.run([sys.executable, *args[1:]], cwd=REPO, check=True, stdout=subprocess.DEVNULL)
    assert out.read_text().partition("\nMade by `")[0] == head
    assert reading.startswith("\n## Reading (hand-written"), reading[:80]


def test_a_papers_100_beside_a_pooled_100_lies_inside():
    """Wilson's top at k = n = 300 is 100 less a rounding error; the page compares the interval
    as it prints it (before, 100.0 (98.7-100.0) said the paper's 100 was outside)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("gs", REPO / "analysis/gridworld_seeds.py")
    gs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gs)
    row = {"scenario": "corner", "assistant": "Oracle", "goal_set": "NG", "trials": 300,
           "successes": 300, "steps": 1500.0, "per_seed": ["100"] * 3,
           "paper_success_pct": "100", "paper_mean_steps": "4.1"}  # fmt: skip
    assert "| 100.0 (98.7-100.0) | 100, 100, 100 | 5.00 | 100 | yes | 4.1 |" in gs.table(
        [row], "corner"
    )
