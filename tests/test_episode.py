"""One shared-control episode for live play and for training (copilot/episode.py).

The same seeded episode (same pilot, same copilot weights, same bonus seed) goes through the live
path (``game_loop.run_episode``: key source, accelerated clock, no browser) and through the
training path (``train.run_copilot_episode`` with its replay buffer): transitions, rewards and
bonuses must be bit-identical.
"""

from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np
import pytest
import torch
from helpers import REPO

from study_server.copilot.agent import Copilot
from study_server.copilot.dqn import DQNConfig
from study_server.copilot.episode import ControlSpec, Episode, transitions
from study_server.copilot.full_pilot import make_pilot
from study_server.copilot.observation import CopilotObservation
from study_server.copilot.train import run_copilot_episode
from study_server.lander.empowerment import EmpowermentConfig
from study_server.lander.env import AveLunarLander
from study_server.server.bonus_pool import BonusPool
from study_server.server.game_loop import AcceleratedClock, EpisodeSetup, PilotKeys, run_episode
from study_server.server.protocol import load_protocol
from study_server.server.recorder import Recorder, read_rrd_steps
from study_server.server.storage import ParticipantStore

torch.set_num_threads(1)
FULL_PILOT = REPO / "checkpoints" / "full_pilot.pt"
COPILOT = REPO / "checkpoints" / "copilot_laggy_emp.pt"
SPEC = ControlSpec(alpha=0.7, c_emp=0.001, empowerment=EmpowermentConfig())
ENV_SEED, PILOT_SEED, BONUS_SEED, MAX_STEPS = 11, 12, 13, 300


def _copilot() -> Copilot:
    # No learning in either path (learning_starts beyond the episode), so both act with the
    # same weights throughout and the comparison is of the step alone.
    return Copilot.load(COPILOT, seed=0, dqn=DQNConfig(learning_starts=10**9))


def _live(
    pilot_name: str, defer_bonus: bool = True, recorder=None, on_frame=None, bonus=None,
    bonus_pool=None,
):  # fmt: skip
    env = AveLunarLander(solo=False, max_steps=MAX_STEPS)
    obs, _ = env.reset(seed=ENV_SEED)
    keys = PilotKeys(make_pilot(pilot_name, FULL_PILOT, 0))
    keys.reset(PILOT_SEED)
    setup = EpisodeSetup(
        key="b1e01a1", env=env, obs=obs, keys=keys, recorder=recorder, copilot=_copilot(),
        spec=SPEC, bonus=bonus or SPEC.bonus(BONUS_SEED), defer_bonus=defer_bonus,
        on_frame=on_frame, bonus_pool=bonus_pool,
    )  # fmt: skip
    result = run_episode(setup, AcceleratedClock(), threading.Event())
    assert result.outcome is not None
    return result.transitions


def _training(pilot_name: str) -> tuple[Copilot, dict]:
    copilot = _copilot()
    rec = run_copilot_episode(
        AveLunarLander(solo=False, max_steps=MAX_STEPS), make_pilot(pilot_name, FULL_PILOT, 0),
        copilot, SPEC, env_seed=ENV_SEED, pilot_seed=PILOT_SEED, bonus=SPEC.bonus(BONUS_SEED),
        learn=True, learning_starts=10**9,
    )  # fmt: skip
    return copilot, rec


@pytest.mark.parametrize("pilot_name", ["laggy", "noisy"])
def test_live_and_training_paths_are_bit_identical(pilot_name):
    """The human's keys and the bonus make alpha_idle matter live: with alpha_idle = alpha (a
    simulated pilot always acts) the two paths must agree to the bit."""
    arrays = _live(pilot_name)
    copilot, rec = _training(pilot_name)
    live = transitions(arrays)
    buf = copilot.learner.buffer
    n = len(buf)
    assert n == len(live) == rec["steps"] == len(arrays["reward"])
    assert rec["outcome"] is not None
    for name, col, i in (("obs", buf.obs, 0), ("next_obs", buf.next_obs, 3)):
        want = np.stack([t[i] for t in live]).astype(np.float32)
        assert np.array_equal(col[:n].numpy(), want), name
    assert np.array_equal(buf.actions[:n].numpy().ravel(), [t.action for t in live])
    assert np.array_equal(buf.actions[:n].numpy().ravel(), arrays["executed_action"])
    rewards = np.array([t.reward for t in live], dtype=np.float32)
    assert np.array_equal(buf.rewards[:n].numpy().ravel(), rewards)
    assert np.array_equal(buf.dones[:n].numpy().ravel(), [float(t.done) for t in live])
    # the bonus: computed on every step but the last, and what both paths added to the reward
    bonus = arrays["emp_bonus"]
    assert np.isnan(bonus[-1]) and np.isfinite(bonus[:-1]).all() and (bonus[:-1] > 0).any()
    assert rec["mean_bonus"] == round(float(np.sum(bonus[:-1].astype(np.float64))) / (n - 1), 6)
    with_bonus = arrays["reward"] + np.float32(SPEC.c_emp) * np.nan_to_num(bonus)
    np.testing.assert_allclose(arrays["copilot_reward"], with_bonus, rtol=1e-6)
    assert rec["return"] == round(float(np.sum(arrays["copilot_reward"].astype(np.float64))), 3)


def test_transitions_from_disk_equal_the_live_ones(tmp_path):
    """The .npz round trip keeps every transition (the final one's next observation too), and
    folders recorded before copilot_final_obs get the same one from the copilot's layout."""
    arrays = _live("laggy")
    np.savez(tmp_path / "e.npz", **arrays)
    with np.load(tmp_path / "e.npz") as z:
        disk = {k: z[k] for k in z.files}
    old = {k: v for k, v in disk.items() if k != "copilot_final_obs"}
    for a, b, c in zip(transitions(arrays), transitions(disk), transitions(old), strict=True):
        for x, y, w in zip(a, b, c, strict=True):
            assert np.array_equal(x, y) and np.array_equal(x, w)
    final = CopilotObservation.with_env_obs(arrays["copilot_obs"][-1], arrays["next_obs"][-1])
    assert np.array_equal(final, arrays["copilot_final_obs"])


def test_the_spec_alone_decides_the_bonus():
    env = AveLunarLander(max_steps=20)
    obs, _ = env.reset(seed=0)
    no_bonus = ControlSpec(alpha=0.5)
    assert no_bonus.bonus(0) is None and SPEC.bonus(0) is not None
    with pytest.raises(ValueError):
        Episode(env, obs, Copilot(seed=0), no_bonus, SPEC.bonus(0))
    with pytest.raises(ValueError):
        Episode(env, obs, Copilot(seed=0), SPEC, None)
    with pytest.raises(ValueError):
        ControlSpec(alpha=0.5, c_emp=float("inf"))
    ep = Episode(env, obs, Copilot(seed=0), no_bonus)
    while not ep.step(1).ended:
        pass
    assert np.isnan(ep.arrays()["emp_bonus"]).all()


def test_idle_tolerance_applies_only_while_no_key_is_held():
    spec = ControlSpec(alpha=0.8, alpha_idle=0.0)
    assert spec.tolerance(True) == 0.8 and spec.tolerance(False) == 0.0
    assert ControlSpec(alpha=0.8).tolerance(False) == 0.8


def test_live_play_computes_no_bonus_during_the_episode():
    """The game loop defers the bonus: no bonus RNG draw happens while the episode is played
    (each would be a bonus computed in a step), all of them once it has ended."""
    bonus = SPEC.bonus(BONUS_SEED)
    start = bonus.rng.bit_generator.state["state"]["state"]
    seen = []
    arrays = _live(
        "laggy", bonus=bonus, on_frame=lambda f: seen.append(bonus.rng.bit_generator.state)
    )
    assert len(seen) == len(arrays["reward"]) > 10
    assert {s["state"]["state"] for s in seen} == {start}  # untouched while playing
    assert bonus.rng.bit_generator.state["state"]["state"] != start  # drawn afterwards
    assert np.isfinite(arrays["emp_bonus"][:-1]).all()


@pytest.mark.parametrize("pilot_name", ["laggy", "noisy"])
def test_deferred_bonus_is_bit_identical_to_the_per_step_bonus(pilot_name):
    """Every column of an episode whose bonuses were settled after it equals the one that
    computed each bonus in its step (NaN where none is computed)."""
    deferred, per_step = _live(pilot_name, True), _live(pilot_name, False)
    assert deferred.keys() == per_step.keys()
    for name in deferred:
        if name in ("server_t", "client_ms"):  # wall-clock stamps
            continue
        assert np.array_equal(deferred[name], per_step[name], equal_nan=True), name
    assert (deferred["emp_bonus"][:-1] > 0).any()


def _same_columns(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for name in a:
        if name not in ("server_t", "client_ms"):  # wall-clock stamps
            assert np.array_equal(a[name], b[name], equal_nan=True), name


@pytest.mark.slow
def test_bonuses_settled_in_the_child_process_are_bit_identical():
    """``serve`` settles bonuses in a child process (server/bonus_pool.py): the columns are
    those of the per-step bonus, and the bonus object's RNG ends where the same calls in this
    process leave it."""
    pool = BonusPool()
    try:
        here, there = SPEC.bonus(BONUS_SEED), SPEC.bonus(BONUS_SEED)
        in_child = _live("noisy", bonus=there, bonus_pool=pool)
        _same_columns(in_child, _live("noisy", False))
        _same_columns(in_child, _live("noisy", bonus=here))
        assert here.rng.bit_generator.state == there.rng.bit_generator.state
        assert pool.in_process == 0  # the child computed them
    finally:
        pool.close()


@pytest.mark.slow
def test_a_killed_bonus_child_costs_nothing_but_its_process(caplog):
    """A child killed (out of memory, an operator): that episode's bonuses are computed in the
    serving process, the same values, one warning; the next settle starts a new child."""
    pool = BonusPool()
    try:
        pool.start()
        (child,) = pool._executor._processes.values()
        child.kill()
        child.join(10)
        want = _live("laggy", False)
        with caplog.at_level("WARNING", logger="study_server.server.bonus_pool"):
            _same_columns(_live("laggy", bonus_pool=pool), want)
        assert pool.in_process == 1
        assert "bonus child process failed" in caplog.text
        _same_columns(_live("laggy", bonus_pool=pool), want)
        assert pool.in_process == 1  # a new child did this one
    finally:
        pool.close()


def test_the_bonus_child_exits_when_its_serving_process_is_killed():
    """SIGKILL leaves the serving process no chance to close its pool: the child goes anyway."""
    import psutil

    code = (
        "from study_server.server.bonus_pool import BonusPool\n"
        "pool = BonusPool(); pool.start()\n"
        "print(*pool._executor._processes, flush=True)\n"
        "import time; time.sleep(600)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        child = psutil.Process(int(parent.stdout.readline()))
        assert child.ppid() == parent.pid
        parent.kill()
        parent.wait(10)
        gone, _ = psutil.wait_procs([child], timeout=10)
        assert gone or child.status() == psutil.STATUS_ZOMBIE
    finally:
        parent.kill()


def test_deferred_bonus_reaches_the_recording(tmp_path):
    """The steps the recorder got during play carry the bonuses settled after it: the episode's
    .rrd holds the same emp_bonus and copilot_reward as its transitions."""
    protocol = load_protocol(REPO / "protocols" / "smoke.toml", check_files=False)
    store = ParticipantStore(tmp_path)
    rec, _ = store.create(protocol)
    recorder = Recorder(tmp_path / rec.id, rec, protocol)
    try:
        arrays = _live("laggy", recorder=recorder)
        recorder.end_episode("b1e01a1", {"outcome": "x"}, arrays)
    finally:
        recorder.close()
    df = read_rrd_steps(tmp_path / rec.id / "rrd" / "b1e01a1.rrd")
    np.testing.assert_array_equal(df["emp_bonus"].to_numpy(np.float32), arrays["emp_bonus"])
    got = df["copilot_reward"].to_numpy(np.float32)
    np.testing.assert_array_equal(got, arrays["copilot_reward"])


def test_unsettled_bonuses_are_not_handed_to_training():
    env = AveLunarLander(solo=False, max_steps=20)
    obs, _ = env.reset(seed=0)
    ep = Episode(env, obs, Copilot(seed=0), SPEC, SPEC.bonus(0), defer_bonus=True)
    step = ep.step(1)
    assert step.emp_bonus is None and step.copilot_reward is None and ep.unsettled == 1
    with pytest.raises(RuntimeError, match="settle_bonus"):
        ep.new_transitions()
    assert np.isnan(ep.arrays()["copilot_reward"]).all()
    assert ep.settle_bonus() == 1 and ep.unsettled == 0
    assert np.isfinite(ep.arrays()["copilot_reward"]).all()
