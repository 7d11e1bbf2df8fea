"""One shared-control episode for live play and for training (copilot/episode.py).

The same seeded episode (same pilot, same copilot weights, same bonus seed) goes through the live
path (``game_loop.run_episode``: key source, accelerated clock, no browser) and through the
training path (``train.run_copilot_episode`` with its replay buffer): transitions, rewards and
bonuses must be bit-identical.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from study_server.copilot.agent import Copilot
from study_server.copilot.dqn import DQNConfig
from study_server.copilot.episode import ControlSpec, Episode, transitions
from study_server.copilot.full_pilot import make_pilot
from study_server.copilot.observation import CopilotObservation
from study_server.copilot.train import run_copilot_episode
from study_server.lander.empowerment import EmpowermentConfig
from study_server.lander.env import AveLunarLander
from study_server.server.game_loop import AcceleratedClock, EpisodeSetup, PilotKeys, run_episode

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]
FULL_PILOT = REPO / "checkpoints" / "full_pilot.pt"
COPILOT = REPO / "checkpoints" / "copilot_laggy_emp.pt"
SPEC = ControlSpec(alpha=0.7, c_emp=0.001, empowerment=EmpowermentConfig())
ENV_SEED, PILOT_SEED, BONUS_SEED, MAX_STEPS = 11, 12, 13, 300


def _copilot() -> Copilot:
    # No learning in either path (learning_starts beyond the episode), so both act with the
    # same weights throughout and the comparison is of the step alone.
    return Copilot.load(COPILOT, seed=0, dqn=DQNConfig(learning_starts=10**9))


def _live(pilot_name: str) -> dict[str, np.ndarray]:
    env = AveLunarLander(solo=False, max_steps=MAX_STEPS)
    obs, _ = env.reset(seed=ENV_SEED)
    keys = PilotKeys(make_pilot(pilot_name, FULL_PILOT, 0))
    keys.reset(PILOT_SEED)
    setup = EpisodeSetup(
        key="b1e01a1", env=env, obs=obs, keys=keys, recorder=None, copilot=_copilot(),
        spec=SPEC, bonus=SPEC.bonus(BONUS_SEED),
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
