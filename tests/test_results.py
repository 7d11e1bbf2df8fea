"""Committed result pages are what their commands make of the committed data."""

from __future__ import annotations

import subprocess
import sys

from test_session import REPO

RESULTS = REPO / "docs" / "results"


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
