"""analysis/original_vs_fixed.py on simulate runs written by simulate's own writers: the contrasts
are the per-seed differences of the right arms, with their t intervals, and bad inputs stop it
with one line."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from dataclasses import asdict

import numpy as np
import pytest
from helpers import REPO
from scipy import stats

from study_server.evaluation.simulation import SimulationRow, SimulationRun, csv_bytes, run_path
from study_server.original_modes import EVERY_SWITCH, OriginalModes

SEEDS = [0, 1, 2, 3, 4, 5]
ARMS = {
    "shadow": OriginalModes(),
    "in_place_original": OriginalModes(rollouts="in_place_original"),
    "in_place_contacts_restored": OriginalModes(rollouts="in_place_contacts_restored"),
}


pytestmark = pytest.mark.slow  # every test runs the script as a subprocess


def _write_run(folder, name, modes, emp, noemp, counted, landed, noemp_sha,
               full_pilot="checkpoints/full_pilot.pt"):  # fmt: skip
    rows = []
    for i, s in enumerate(SEEDS):
        for cond, success, sha in (("noemp", noemp[i], noemp_sha[i]), ("emp", emp[i], None)):
            stem = f"{name}_{cond}_s{s}"
            ckpt = f"runs/test/{stem}.pt"
            sha = sha or f"{stem}-sha"
            rows.append(SimulationRow(
                pilot="noisy", condition=cond, seed=s, alpha=0.6, episodes=100,
                success_pct=success, landing_pct=success, success_not_landing_pct=0.0,
                train_success_last_100=counted[i] / 100 if cond == "emp" else 0.1,
                train_landing_last_100=landed[i] / 100 if cond == "emp" else 0.1,
                c_emp=0.001 if cond == "emp" else 0.0, checkpoint=ckpt, checkpoint_sha256=sha,
                original=modes.label(),
            ))  # fmt: skip
            manifest = {"env_steps": 1000, "wall_seconds": 36.0, "episodes_done": 500,
                        "code_version": {"commit": "abcdef1234567890", "dirty": False}}  # fmt: skip
            (folder / "original-copilots" / f"{stem}.json").write_text(json.dumps(manifest))
    csv_path = folder / f"original-noisy-{name}.csv"
    csv_path.write_bytes(csv_bytes(rows))
    run = SimulationRun(
        command="study-server simulate", commit=None, dirty=None, wall_minutes=2.0,
        full_pilot=full_pilot, full_pilot_sha256=None, seeds=tuple(SEEDS),
        seed_offset=0, eval_episodes=100, max_steps=1000, c_emp=0.001, estimator="pooled",
        original=None if modes.is_clean else asdict(modes),
    )  # fmt: skip
    run_path(csv_path).write_bytes(run.json_bytes())
    return csv_path


def _runs(tmp_path, bad_noemp=False):
    (tmp_path / "original-copilots").mkdir()
    rng = np.random.default_rng(0)
    noemp = rng.uniform(5, 15, size=6).round(1)
    data, paths = {}, []
    for k, (name, modes) in enumerate(ARMS.items()):
        emp = (noemp + rng.normal(3 * k, 2, size=6)).round(1)
        landed = rng.uniform(5, 20, size=6).round(1)
        counted = (landed + (4 if name == "in_place_original" else 0)).round(1)
        shas = [f"noemp_s{s}-sha" for s in SEEDS]
        if bad_noemp and k == 2:
            shas[3] = "another"
        data[name] = (emp, counted, landed)
        paths.append(_write_run(tmp_path, name, modes, emp, noemp, counted, landed, shas))
    return paths, noemp, data


def _script(tmp_path, paths):
    out = tmp_path / "original-vs-fixed.md"
    cmd = [sys.executable, "analysis/original_vs_fixed.py", "--out", str(out), *map(str, paths)]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True), out


def _interval(d):
    half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
    return f"{d.mean():+.1f} ({d.mean() - half:+.1f} to {d.mean() + half:+.1f})"


def test_contrasts_are_the_paired_differences_of_their_arms(tmp_path):
    paths, noemp, data = _runs(tmp_path)
    done, out = _script(tmp_path, paths)
    assert done.returncode == 0, done.stderr
    page = out.read_text()
    rows = {line.split(" | ")[0].lstrip("| "): line for line in page.splitlines()}
    perturbed = rows["the perturbed game: in-place emp - shadow emp"]
    ev, counted, landed = perturbed.strip("| ").split(" | ")[1:]
    assert ev == _interval(data["in_place_original"][0] - data["shadow"][0])
    assert counted == _interval(data["in_place_original"][1] - data["shadow"][1])
    assert landed == _interval(data["in_place_original"][2] - data["shadow"][2])
    bonus = rows["the bonus on a clean game: shadow emp - no emp"].strip("| ").split(" | ")[1]
    assert bonus == _interval(data["shadow"][0] - noemp)
    # The in-place arm counts 4 points more successes than it landed, every seed.
    arm = rows["rollouts=in_place_original"].strip("| ").split(" | ")
    assert arm[6] == "+4.0 (every seed)"
    # The paper's Noisy effect (+22.2) lies far above this data's (about +3 +- 2 per seed).
    assert "+22.2 (30.7 - 8.5, each the best copilot of its selection), outside" in page
    # No double-query run given: its contrasts are left out, not shown empty, and the page names
    # the switch among those on in no copilot training.
    assert "the double query alone" not in page and "q2" not in page
    untested = page.partition("## What this does not test")[2]
    assert "- the pilot's double query (`pilot_queries_per_step = 2`)." in untested
    assert "Noisy: `rollouts`, one at a time." in page
    _check_tests_table(page, data, noemp)
    assert "24 copilots trained" in page  # 6 shared no-emp + 3 x 6 emp
    assert "Trained at commit abcdef123456.\n" in page  # the manifests' code_version
    assert re.search(r"Made by `python analysis/original_vs_fixed.py --out \S+ ", page)
    # The page is a function of its inputs: a second run writes the same bytes.
    first = out.read_bytes()
    assert _script(tmp_path, paths)[0].returncode == 0 and out.read_bytes() == first


def _check_tests_table(page, data, noemp):
    """The table of how strong each contrast is, against scipy and Holm's rule written out."""
    diffs = {
        "the original's emp effect: in-place rollouts' emp - no emp":
            data["in_place_original"][0] - noemp,
        "the bonus on a clean game: shadow emp - no emp": data["shadow"][0] - noemp,
        "the perturbed game: in-place emp - shadow emp":
            data["in_place_original"][0] - data["shadow"][0],
        "of it, the stale contact flags: in-place emp - in-place, flags restored, emp":
            data["in_place_original"][0] - data["in_place_contacts_restored"][0],
        "of it, the rest: in-place, flags restored, emp - shadow emp":
            data["in_place_contacts_restored"][0] - data["shadow"][0],
    }  # fmt: skip
    table = {
        cells[1]: cells
        for line in page.splitlines()
        if line.startswith("| Noisy | ") and (cells := line.strip("| ").split(" | "))
    }
    assert set(table) == set(diffs) and "The family: the 5 evaluation contrasts" in page
    p = {name: stats.ttest_1samp(d, 0.0).pvalue for name, d in diffs.items()}
    order = sorted(p, key=p.get)
    holm, running = {}, 0.0
    for rank, name in enumerate(order):
        running = max(running, min(1.0, (len(order) - rank) * p[name]))
        holm[name] = running
    for name, d in diffs.items():
        _, _, n, interval, sd, p_t, p_holm, p_flip, mde = table[name]
        assert (n, interval, sd) == ("6", _interval(d), f"{d.std(ddof=1):.1f}")
        assert (p_t, p_holm) == (f"{p[name]:.4f}", f"{holm[name]:.4f}")
        flip = stats.permutation_test((d,), np.mean, permutation_type="samples",
                                      n_resamples=np.inf).pvalue  # fmt: skip
        assert p_flip == f"{flip:.4f}"
        # 80 % power at the printed effect, to its rounding.
        crit = stats.t.ppf(0.975, 5)
        power = [stats.nct.sf(crit, 5, x * np.sqrt(6) / d.std(ddof=1))
                 for x in (float(mde) - 0.05, float(mde) + 0.05)]  # fmt: skip
        assert power[0] < 0.8 < power[1]
    assert "0.031 at 6 seeds" in page


def test_different_noemp_copilots_across_rollout_modes_are_refused(tmp_path):
    paths, _, _ = _runs(tmp_path, bad_noemp=True)
    done, out = _script(tmp_path, paths)
    assert done.returncode == 1 and not out.exists()
    assert "no-emp copilot of seed 3 is not" in done.stderr.strip().splitlines()[-1]


def test_the_same_switches_twice_are_refused(tmp_path):
    paths, _, _ = _runs(tmp_path)
    copy = tmp_path / "copy.csv"
    copy.write_bytes(paths[0].read_bytes())
    run_path(copy).write_bytes(run_path(paths[0]).read_bytes())
    done, _ = _script(tmp_path, [*paths, copy])
    assert done.returncode == 1 and "the same switches twice" in done.stderr


@pytest.mark.parametrize("missing", ["run", "manifest"])
def test_missing_inputs_say_which(tmp_path, missing):
    paths, _, _ = _runs(tmp_path)
    if missing == "run":
        run_path(paths[1]).unlink()
        want = "not a `study-server simulate` run record"
    else:
        next((tmp_path / "original-copilots").glob("shadow_emp_s0.json")).unlink()
        want = "no manifest for runs/test/shadow_emp_s0.pt"
    done, _ = _script(tmp_path, paths)
    assert done.returncode == 1 and want in done.stderr.strip().splitlines()[-1]


def test_the_grids_arms_without_a_run_are_named_as_still_to_run(tmp_path):
    """A page made while the sweep goes on says which of the grid's sets of switches it waits
    for, and leaves out the contrasts that need them."""
    paths, _, _ = _runs(tmp_path)
    grid = tmp_path / "grid.toml"
    grid.write_text(
        '[base]\nepisodes = 500\n[[grid]]\npilot = ["noisy"]\nseed = [0, 1]\n'
        '"original.rollouts" = ["shadow", "in_place_original", "in_place_contacts_restored"]\n'
        'c_emp = [0.0, 0.001]\n[[grid]]\npilot = ["laggy"]\nseed = [0]\n'
        '"original.pilot_queries_per_step" = [2]\nc_emp = [0.0, 0.001]\n'
    )
    out = tmp_path / "original-vs-fixed.md"
    cmd = [sys.executable, "analysis/original_vs_fixed.py", "--out", str(out), "--grid", str(grid)]
    done = subprocess.run([*cmd, *map(str, paths[:2])], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    page = out.read_text()
    section = page.split("## Still to run\n")[1].split("\n## ")[0]
    assert section.strip().splitlines()[-2:] == [
        "- Noisy: `rollouts=in_place_contacts_restored`",
        "- Laggy: `pilot_queries_per_step=2`",
    ]
    assert "flags restored" not in page.split("## Noisy")[1]  # its contrasts wait for the run
    assert f"--grid {grid}" in page.splitlines()[-1]
    # With every arm of the grid run, the section goes.
    grid.write_text(grid.read_text().split('[[grid]]\npilot = ["laggy"]')[0])
    done = subprocess.run([*cmd, *map(str, paths)], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "Still to run" not in out.read_text()


def test_the_all_at_once_arm_has_its_own_no_emp_copilots_and_contrasts(tmp_path):
    """An arm with every original switch on (its own no-emp copilots, trained in that pipeline)
    beside the clean one: its emp effect, and each of its columns against the clean pipeline's,
    paired on seed; the paper's Noisy gap is placed against its interval too."""
    (tmp_path / "original-copilots").mkdir()
    rng = np.random.default_rng(1)
    noemp, emp = rng.uniform(5, 15, size=6).round(1), rng.uniform(5, 15, size=6).round(1)
    all_noemp = (noemp + rng.normal(2, 3, size=6)).round(1)
    all_emp = (all_noemp + rng.normal(20, 2, size=6)).round(1)
    landed = rng.uniform(5, 20, size=6).round(1)
    clean_sha = [f"noemp_s{s}-sha" for s in SEEDS]
    paths = [
        _write_run(tmp_path, "shadow", OriginalModes(), emp, noemp, landed, landed, clean_sha),
        _write_run(tmp_path, "all", EVERY_SWITCH, all_emp, all_noemp, landed + 3, landed,
                   [None] * 6, "docs/results/original-full-pilots/full_pilot_s{seed}.pt"),
    ]  # fmt: skip
    done, out = _script(tmp_path, paths)
    assert done.returncode == 0, done.stderr
    page = out.read_text()
    rows = {line.split(" | ")[0].lstrip("| "): line for line in page.splitlines()}
    cell = {n: line.strip("| ").split(" | ")[1] for n, line in rows.items() if " | " in line}
    assert cell["every switch at once: all at once emp - all at once no emp"] == _interval(
        all_emp - all_noemp
    )
    assert cell["the original pipeline without the bonus: all at once no emp - no emp"] == (
        _interval(all_noemp - noemp)
    )
    assert cell["the original pipeline with the bonus: all at once emp - shadow emp"] == (
        _interval(all_emp - emp)
    )
    assert rows["every switch at once"].strip("| ").split(" | ")[6] == "+3.0 (every seed)"
    summary = page.split("## Summary\n")[1].split("\n## ")[0]
    effect = _interval(all_emp - all_noemp)
    assert f"the emp effect with every original switch at once {effect}" in summary
    d = all_emp - all_noemp
    half = stats.t.ppf(0.975, 5) * d.std(ddof=1) / np.sqrt(6)
    where = "inside" if d.mean() - half <= 22.2 <= d.mean() + half else "outside"
    assert f"selection), {where} the all-at-once emp effect's interval here." in summary
    assert "(1 arm(s) with several at once)" in page
    untested = page.split("## What this does not test\n")[1]
    assert "on in no copilot training here:\n\n- none.\n" in untested
    assert "every arm here flies" not in untested  # the all-at-once arm flies one pilot a seed
    assert "24 copilots trained" in page  # 6 + 6 clean, 6 + 6 all at once
