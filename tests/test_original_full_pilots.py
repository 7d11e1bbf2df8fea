"""analysis/original_full_pilots.py on two full pilots trained as the original did (tiny runs):
the page lists each with its kept step, the seeds' mean, and is made again from its CSV alone."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest
from helpers import REPO

CLI = [sys.executable, "-m", "study_server.cli"]


def _run(args):
    done = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


@pytest.mark.slow
def test_full_pilots_page_and_its_render_from_the_csv(tmp_path):
    pilots = [tmp_path / f"full_pilot_s{seed}.pt" for seed in (0, 1)]
    trainings = [  # both at once: a few seconds of CPU each, on two cores
        subprocess.Popen(
            [*CLI, "train-pilot", "--steps", "1200", "--max-steps", "20", "--learning-starts",
             "100", "--selection", "mean_reward", "--checkpoint-every", "200", "--eval-every",
             "600", "--eval-episodes", "2", "--test-episodes", "2", "--lr", "1e-3", "--seed",
             str(seed), "--out", str(out)],
            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )
        for seed, out in enumerate(pilots)
    ]  # fmt: skip
    for proc in trainings:
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-3000:]
    page = tmp_path / "pilots.md"
    _run([sys.executable, "analysis/original_full_pilots.py", "--episodes", "3", "--out",
          str(page), *map(str, pilots)])  # fmt: skip
    text = page.read_text()
    rows = list(csv.DictReader(open(page.with_suffix(".csv"), newline="")))
    assert len(rows) == 3 * 3 * 2  # (shipped + 2) full pilots x 3 pilots x 2 epsilons
    outcomes = ("success", "crash", "off_screen", "timeout", "asleep_off_pad")
    assert all(sum(int(r[k]) for k in outcomes) == 3 for r in rows)
    for seed, path in enumerate(pilots):
        kept = json.loads(path.with_suffix(".json").read_text())["selected"]["step"]
        line = next(x for x in text.splitlines() if x.startswith(f"| `{path.name}` |"))
        assert line.split(" | ")[1:3] == [str(seed), str(kept)]
    assert "| mean ± sd of the 2 seeds |" in text and "| shipped (ours" in text
    page.unlink()
    _run([sys.executable, "analysis/original_full_pilots.py", "--render",
          str(page.with_suffix(".csv"))])  # fmt: skip
    assert page.read_text() == text


@pytest.mark.slow
def test_full_pilots_page_is_rendered_from_its_committed_csv(tmp_path):
    """The committed page of the original's per-seed full pilots is, byte for byte, what
    `--render` makes of its committed CSV and the committed pilots' manifests."""
    committed = REPO / "docs" / "results" / "original-full-pilots.md"
    out = tmp_path / "page.md"
    _run([sys.executable, "analysis/original_full_pilots.py", "--render",
          str(committed.with_suffix(".csv")), "--out", str(out)])  # fmt: skip
    assert out.read_bytes() == committed.read_bytes()
