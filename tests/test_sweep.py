"""Sweeps: real trainings in real worker processes (and Ray tasks), cached by their key.

Tiny budgets (3 episodes of at most 200 steps, learning from step 100), with and without the
empowerment bonus, on the shipped full pilot's Laggy pilot.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import pytest
from helpers import REPO

from study_server.copilot.sweep import SweepConfig, run_trainings, train_one
from study_server.copilot.sweep_grid import GridError, load_grid, parse_grid
from study_server.copilot.train import PretrainConfig
from study_server.copilot.training_key import (
    NOT_IN_KEY,
    cache_key,
    code_inputs,
    finished,
    plan,
    resume_path,
    training_inputs,
)
from study_server.evaluation.synthetic import full_pilot_checkpoint
from study_server.original_modes import OriginalModes
from study_server.provenance import sha256_file

CLI = [sys.executable, "-m", "study_server.cli"]
TINY = {"episodes": 3, "learning_starts": 100, "max_steps": 200, "quiet": True}


@pytest.fixture(scope="module")
def full_pilot(tmp_path_factory) -> str:
    return str(full_pilot_checkpoint(tmp_path_factory.mktemp("full")))


def tiny(full_pilot: str, **kw) -> PretrainConfig:
    return PretrainConfig(pilot="laggy", full_pilot=full_pilot, **{**TINY, **kw})


def alone(cfg: PretrainConfig, path: Path) -> dict:
    """The training as `pretrain` runs it: in this process, writing its own files."""
    replace(cfg, out=str(path)).train(write=True)
    return json.loads(path.with_suffix(".json").read_text())


@pytest.mark.slow
def test_parallel_sweep_is_bit_identical_to_each_training_alone_and_is_never_redone(
    tmp_path, full_pilot, capsys
):
    configs = [tiny(full_pilot, c_emp=c) for c in (0.0, 0.001)]
    trainings = plan(configs, tmp_path / "sweep")
    manifests = run_trainings(trainings, workers=2)
    assert "2 trainings: 0 finished before, 2 to train on 2 worker process(es)" in (
        capsys.readouterr().out
    )
    for cfg, t in zip(configs, trainings, strict=True):
        solo = alone(cfg, tmp_path / f"alone_{cfg.c_emp:g}.pt")
        swept = json.loads(t.path.with_suffix(".json").read_text())
        assert swept == manifests[t.key]
        # The same weights to the bit, and the same training episode by episode.
        assert sha256_file(t.path) == swept["checkpoint_sha256"] == solo["checkpoint_sha256"]
        assert swept["episodes"] == solo["episodes"] and swept["updates"] == solo["updates"] > 0
        # pretrain's manifest, plus the key and what it is the hash of.
        assert set(swept) - set(solo) == {"cache_key", "cache_inputs"}
        assert swept["cache_key"] == t.key == cache_key(swept["cache_inputs"])
        assert swept["config"]["c_emp"] == cfg.c_emp and swept["complete"]
    assert all(e["mean_bonus"] > 0 for e in manifests[trainings[1].key]["episodes"])

    # Run again: every training is found, nothing is trained or written.
    stamps = [os.stat(t.path).st_mtime_ns for t in trainings]
    assert run_trainings(plan(configs, tmp_path / "sweep"), workers=2) == manifests
    assert "2 trainings: 2 finished before, 0 to train" in capsys.readouterr().out
    assert [os.stat(t.path).st_mtime_ns for t in trainings] == stamps


def test_the_key_holds_every_setting_that_changes_a_training_and_nothing_else(full_pilot):
    code = code_inputs()
    # The original's checkpoint rule on, so that its check interval is read (off: below).
    ruled = OriginalModes(selection="mean_step_reward")
    base = tiny(full_pilot, c_emp=0.001, eval_every=2, original=ruled)

    def key(cfg: PretrainConfig, sha: str | None = "f" * 64, code=code) -> str:
        return cache_key(training_inputs(cfg, code, sha))

    other = {
        bool: lambda v: not v, int: lambda v: v + 1, float: lambda v: v * 2 + 0.25,
        str: lambda v: v + "x", type(None): lambda v: 0.5,
        OriginalModes: lambda v: replace(v, history_reset=not v.history_reset),
    }  # fmt: skip
    changed = {"pilot": "noisy", "estimator": "trace"}
    for f in fields(PretrainConfig):
        value = getattr(base, f.name)
        new = changed[f.name] if f.name in changed else other[type(value)](value)
        differs = key(replace(base, **{f.name: new})) != key(base)
        assert differs == (f.name not in NOT_IN_KEY), f.name
    # The pilot's tolerance resolved (default or given), a number however written, the full
    # pilot by its content and the code by its source.
    assert key(replace(base, alpha=0.7)) == key(base) and base.alpha is None
    assert key(replace(base, c_emp=0)) == key(replace(base, c_emp=0.0))
    assert key(base, sha="e" * 64) != key(base)
    # Settings that the training does not read: the bonus's without a bonus, the size of the
    # selection evaluations without them.
    noemp = replace(base, c_emp=0.0)
    assert key(replace(noemp, estimator="trace", horizon=3)) == key(noemp) != key(base)
    assert key(replace(base, eval_every=0, eval_episodes=7)) == key(replace(base, eval_every=0))
    clean = replace(base, original=OriginalModes())
    assert key(replace(clean, checkpoint_every=7)) == key(clean) != key(base)
    assert key(base, code={**code, "source_sha256": "0" * 64}) != key(base)


@pytest.mark.slow
def test_an_interrupted_sweep_goes_on_with_the_rest(tmp_path, full_pilot):
    grid = tmp_path / "grid.toml"
    # Two short trainings run first on the two workers, then two longer ones: killing the sweep
    # when the first checkpoint appears leaves the longer ones unfinished. Long by a margin: with
    # 5 episodes, a clean-clone run once saw a long one end before the first manifest was there.
    grid.write_text(
        f'[base]\npilot = "laggy"\nfull_pilot = "{full_pilot}"\nlearning_starts = 100\n'
        "max_steps = 200\n[grid]\nepisodes = [3, 20]\nc_emp = [0.0, 0.001]\n"
    )
    out = tmp_path / "out"
    cmd = [*CLI, "sweep", "--grid", str(grid), "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--workers", "2"], start_new_session=True,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 180
        while not list(out.glob("*.json")) and time.monotonic() < deadline:
            assert proc.poll() is None, "the sweep ended before it was killed"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its workers, all at once
        proc.wait()
    trainings = SweepConfig(grid=str(grid), out=str(out)).trainings()
    done = [t for t in trainings if finished(t) is not None]
    assert 1 <= len(done) <= 2 and all(t.config.episodes == 3 for t in done)
    # Half-written ones: a manifest that says the training did not end (as pretrain's periodic
    # saves do), a checkpoint that is not the one its manifest names. Both are trained again.
    rest = [t for t in trainings if t not in done]
    model = json.loads(done[0].path.with_suffix(".json").read_text())
    for t, complete in zip(rest, (False, True), strict=False):
        t.path.write_bytes(done[0].path.read_bytes() if not complete else b"half a checkpoint")
        manifest = {**model, "cache_key": t.key, "complete": complete}
        t.path.with_suffix(".json").write_text(json.dumps(manifest))
        assert finished(t) is None
    stamps = {t.key: os.stat(t.path).st_mtime_ns for t in done}

    dry = subprocess.run([*cmd, "--dry-run"], capture_output=True, text=True, timeout=120)
    assert dry.returncode == 0, dry.stderr
    assert f"4 trainings in {grid}: {len(done)} finished, {4 - len(done)} to train" in dry.stdout
    assert dry.stdout.count(" finished  ") == len(done)
    # What varies across the grid, per training.
    assert dry.stdout.count("  c_emp=0.001 episodes=20\n") == 1

    manifests = run_trainings(trainings, workers=2)
    assert len(manifests) == 4 and all(finished(t) == manifests[t.key] for t in trainings)
    for t in rest:
        m = manifests[t.key]
        assert (m["episodes_done"], m["config"]["c_emp"]) == (t.config.episodes, t.config.c_emp)
    assert {t.key: os.stat(t.path).st_mtime_ns for t in done} == stamps  # not retrained


@pytest.mark.slow
def test_a_sweep_goes_on_from_committed_manifests_and_checkpoints(tmp_path, full_pilot, capsys):
    """A sweep longer than one machine's life: its finished trainings are committed (the
    portable manifest and the checkpoint, ``analysis/portable_manifests.py
    --with-checkpoints``), and a fresh machine's sweep, given that folder's files as its
    ``--out``, trains only the rest."""
    configs = [tiny(full_pilot, c_emp=0.0), tiny(full_pilot, c_emp=0.0, seed=1)]
    first = plan(configs[:1], tmp_path / "machine1")
    run_trainings(first, workers=1)
    committed = tmp_path / "committed"
    export = [sys.executable, "analysis/portable_manifests.py", "--with-checkpoints", "--to"]
    subprocess.run([*export, str(committed), str(first[0].path.with_suffix(".json"))],
                   cwd=REPO, check=True)  # fmt: skip
    assert sorted(p.suffix for p in committed.iterdir()) == [".json", ".pt"]
    # A checkpoint that is not the one its manifest names is refused, not copied.
    first[0].path.write_bytes(b"torn")
    bad = subprocess.run([*export, str(tmp_path / "x"), str(first[0].path.with_suffix(".json"))],
                         cwd=REPO, capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 1 and "not the checkpoint" in bad.stderr
    assert not (tmp_path / "x" / first[0].path.name).exists()

    fresh = tmp_path / "machine2"
    fresh.mkdir()
    for f in committed.iterdir():
        (fresh / f.name).write_bytes(f.read_bytes())
    capsys.readouterr()
    trainings = plan(configs, fresh)
    assert finished(trainings[0]) is not None
    run_trainings(trainings, workers=1)
    assert "2 trainings: 1 finished before, 1 to train" in capsys.readouterr().out


@pytest.mark.slow
def test_a_sweep_training_stopped_mid_way_goes_on_from_its_resume_file(tmp_path, full_pilot):
    """A worker's training saves its state beside its checkpoint; stopped after a save, the same
    training goes on from it to the bytes of the training never stopped, and removes the file."""
    import study_server.copilot.resume as resume

    cfg = tiny(full_pilot, episodes=4, save_every=1, c_emp=0.001, learning_starts=50)
    (t,) = plan([cfg], tmp_path / "out")
    t.path.parent.mkdir(parents=True)
    saved, calls = resume.save, []

    def save_then_stop(*a, **k):
        saved(*a, **k)
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt

    resume.save = save_then_stop
    try:
        with pytest.raises(KeyboardInterrupt):
            train_one(t, quiet=True)
    finally:
        resume.save = saved
    assert resume_path(t.path).exists()
    result = train_one(t, quiet=True)
    assert not resume_path(t.path).exists()
    whole = alone(cfg, tmp_path / "alone.pt")
    assert result.manifest["checkpoint_sha256"] == whole["checkpoint_sha256"]
    assert result.manifest["episodes"] == whole["episodes"]


@pytest.mark.slow
def test_a_training_that_fails_does_not_stop_the_others(tmp_path, full_pilot):
    broken = tmp_path / "broken_pilot.pt"
    broken.write_bytes(b"not a checkpoint")  # read and hashed for the key; fails to load
    good = tiny(full_pilot, c_emp=0.0)
    trainings = plan([good, replace(good, full_pilot=str(broken))], tmp_path / "out")
    with pytest.raises(SystemExit, match=r"^1 of 2 trainings failed .*laggy c_emp=0 seed 0"):
        run_trainings(trainings, workers=2)
    assert finished(trainings[0]) is not None and finished(trainings[1]) is None
    # Again: the good one is found, only the broken one is tried (and fails) again.
    with pytest.raises(SystemExit, match=r"^1 of 2 trainings failed"):
        run_trainings(trainings, workers=1)
    # A worker that runs other code than the key names refuses to train.
    other_code = {**trainings[0].inputs["code"], "source_sha256": "0" * 64}
    with pytest.raises(RuntimeError, match=r"worker's code is not the code the sweep was keyed"):
        train_one(replace(trainings[0], inputs={**trainings[0].inputs, "code": other_code}))
    with pytest.raises(SystemExit, match=r"nothing.pt: cannot read the full pilot's checkpoint"):
        plan([replace(good, full_pilot=str(tmp_path / "nothing.pt"))], tmp_path / "out")


def test_the_committed_example_grid_and_one_line_errors_for_careless_ones(tmp_path):
    examples = sorted((REPO / "analysis" / "sweeps").glob("*.toml"))
    assert examples
    for path in examples:
        configs = load_grid(path)
        points = {(c.pilot, c.seed, c.c_emp, c.original) for c in configs}
        assert configs and len(points) == len(configs)
    table = load_grid(REPO / "analysis" / "sweeps" / "simulation.toml")
    assert len(table) == 2 * 4 * 2 and {c.c_emp for c in table} == {0.0, 0.001}
    assert all(c.episodes == 500 and c.quiet for c in table)

    configs = parse_grid({"base": {"c_emp": 0}, "grid": {"seed": [0, 1], "pilot": ["noop"]}}, "g")
    assert [(c.seed, c.pilot, c.c_emp) for c in configs] == [(0, "noop", 0.0), (1, "noop", 0.0)]
    assert isinstance(configs[0].c_emp, float)
    bad = {
        "g: grid.seed: item 2 must be an integer, got a string 'x'": {"grid": {"seed": [0, "x"]}},
        "g: base.pilot: must be one of 'laggy', 'noisy', 'noop', 'sensor', 'full', got 'lazy'": {
            "base": {"pilot": "lazy"}
        },
        "g: base.c-emp: unknown key (did you mean c_emp?)": {"base": {"c-emp": 0.1}},
        "g: base.out: not a grid setting (the sweep names each checkpoint itself, under --out)": {
            "base": {"out": "x.pt"}
        },
        "g: grid.seed: also set in [base] (a key is fixed or swept, not both)": {
            "base": {"seed": 1}, "grid": {"seed": [1, 2]}
        },
        "g: grid.seed: must be a non-empty array, got 3": {"grid": {"seed": 3}},
        "g: grid.seed: has a value twice: [1, 1]": {"grid": {"seed": [1, 1]}},
        "g: grid.c_emp: item 1 must be in [0, inf], got -0.1": {"grid": {"c_emp": [-0.1]}},
        "g: base.quiet: not a grid setting (sweep trainings are always quiet)": {
            "base": {"quiet": False}
        },
        "g: base.resume_file: not a grid setting (each training saves its state beside its "
        "checkpoint; save_every: how often)": {"base": {"resume_file": "x.pt"}},
        "g: base.episodes: must be an integer, got a boolean True": {"base": {"episodes": True}},
        "g: trainings: unknown table (allowed: base, grid)": {"trainings": {}},
        "g: base: must be a table, got an integer 1": {"base": 1},
    }  # fmt: skip
    for message, data in bad.items():
        with pytest.raises(GridError) as e:
            parse_grid(data, "g")
        assert str(e.value) == message
    broken = tmp_path / "broken.toml"
    broken.write_text("[grid\nseed = [0]\n")
    with pytest.raises(GridError, match=r"^\S*broken.toml: TOML syntax error: "):
        load_grid(broken)
    with pytest.raises(GridError, match=r"missing.toml: cannot read: No such file"):
        load_grid(tmp_path / "missing.toml")


@pytest.mark.slow
def test_ray_tasks_write_the_same_manifests_as_local_workers(tmp_path, full_pilot):
    pytest.importorskip("ray", reason="Ray is not installed: pip install 'study-server[cluster]'")
    configs = [tiny(full_pilot, c_emp=c, seed=1) for c in (0.0, 0.001)]
    local = run_trainings(plan(configs, tmp_path / "local"), workers=1)
    on_ray = plan(configs, tmp_path / "ray")
    manifests = run_trainings(on_ray, workers=2, ray_address="local")
    for t in on_ray:
        assert finished(t) == manifests[t.key]
        here, there = dict(local[t.key]), dict(manifests[t.key])
        assert here.pop("wall_seconds") > 0 and there.pop("wall_seconds") > 0
        here_config, there_config = here.pop("config"), there.pop("config")
        # Where each wrote (its checkpoint, its resume file) differs; every setting is the same.
        for where in ("out", "resume_file"):
            assert here_config.pop(where) != there_config.pop(where)
        assert here_config == there_config
        assert here == there  # checkpoint sha256, episodes, cache key, code version, ...
