"""`study-server dry-run` through the real CLI: scripted participants on protocols/smoke.toml,
both orders, a report that says it is a dry run, in a fresh folder (never participants/)."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import REPO, SMOKE, cli

FULL_PILOT = REPO / "checkpoints" / "full_pilot.pt"


@pytest.mark.slow
def test_dry_run_reports_both_orders_and_says_so(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "study_server.cli", "dry-run", "--protocol", str(SMOKE),
         "--bots", "2", "--full-pilot", str(FULL_PILOT)],
        capture_output=True, text=True, cwd=tmp_path, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    summary, path = res.stdout.strip().splitlines()[-2:]
    report = Path(path)
    if not report.is_absolute():
        report = tmp_path / report
    # A fresh folder under runs/dry-run/ of the working directory holds data and report.
    run = report.parent.parent
    assert run.parent == tmp_path / "runs" / "dry-run", report
    assert report == run / "report" / "report.md"
    assert sorted(p.name for p in (run / "participants").iterdir() if p.is_dir()) == [
        "P001",
        "P002",
    ]
    assert summary.startswith("dry run: 2 scripted participants (1 laggy, 1 noisy; orders ")
    assert "emp -> noemp x1, noemp -> emp x1" in summary and "2 included, 0 excluded" in summary

    text = report.read_text()
    assert text.startswith("DRY RUN: scripted participants, not data.")
    with open(report.parent / "participants.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert sorted(r["order"] for r in rows) == ["emp>noemp", "noemp>emp"]
    assert all(r["included"] == "yes" for r in rows)
    assert "| emp>noemp |" in text and "| noemp>emp |" in text  # the per-participant table


@pytest.mark.slow
def test_dry_run_never_mixes_with_existing_participants(tmp_path):
    data = tmp_path / "participants"
    (data / "P001").mkdir(parents=True)
    res = cli("dry-run", "--protocol", str(SMOKE), "--bots", "2", "--data", str(data), cwd=tmp_path)
    assert res.returncode == 1
    assert (
        res.stderr.startswith(f"error: --data {data} is not empty") and res.stderr.count("\n") == 1
    )
    assert [p.name for p in data.iterdir()] == ["P001"]
