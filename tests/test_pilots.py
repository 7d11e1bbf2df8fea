"""Simulated pilots and the keyboard pilot (real env, real full-pilot network)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from study_server.copilot.checkpoint import save_qnet
from study_server.copilot.full_pilot import load_full_pilot, make_pilot
from study_server.copilot.network import DuelingQNet
from study_server.copilot.train import control_spec, run_copilot_episode
from study_server.lander.env import AveLunarLander
from study_server.lander.keys import KEY_LEFT, KEY_RIGHT, KEY_UP, keys_to_action
from study_server.lander.pilots import (
    FullPilot,
    KeyboardPilot,
    LaggyPilot,
    NoisyPilot,
    NoopPilot,
    SensorPilot,
    noisy_remap,
)

torch.set_num_threads(1)  # tiny nets: threads only add overhead, and the cores are shared
SHIPPED_FULL_PILOT = Path(__file__).resolve().parents[1] / "checkpoints" / "full_pilot.pt"


@pytest.fixture(scope="module")
def full_ckpt(tmp_path_factory) -> Path:
    """A real (randomly initialised) full-pilot network saved as a checkpoint."""
    path = tmp_path_factory.mktemp("pilot") / "full.pt"
    save_qnet(path, DuelingQNet(9, seed=0), {})
    return path


def test_noisy_remap_exact_for_all_actions_and_both_k():
    # a' = (a + 3) % 6, then a'' = 3 * (a' // 3) + (a' + k) % 3, worked out by hand:
    expected = {
        (0, 1): 4, (0, 2): 5, (1, 1): 5, (1, 2): 3, (2, 1): 3, (2, 2): 4,
        (3, 1): 1, (3, 2): 2, (4, 1): 2, (4, 2): 0, (5, 1): 0, (5, 2): 1,
    }  # fmt: skip
    for (a, k), want in expected.items():
        got = noisy_remap(a, k)
        assert got == want, (a, k)
        assert (got >= 3) != (a >= 3)  # the main engine is flipped
        assert got % 3 != a % 3  # and the steering changed


def test_keyboard_mapping_all_masks():
    table = {
        0: 1, KEY_UP: 4, KEY_LEFT: 0, KEY_RIGHT: 2, KEY_LEFT | KEY_RIGHT: 1,
        KEY_UP | KEY_LEFT: 3, KEY_UP | KEY_RIGHT: 5, KEY_UP | KEY_LEFT | KEY_RIGHT: 4,
    }  # fmt: skip
    for mask, action in table.items():
        assert keys_to_action(mask) == action, mask
    kb = KeyboardPilot()
    assert kb.act(np.zeros(9)) == 1 and not kb.any_key_held
    kb.set_keys(KEY_UP | KEY_RIGHT)
    assert kb.act(np.zeros(9)) == 5 and kb.any_key_held
    kb.reset(seed=0)
    assert kb.act(np.zeros(9)) == 1


def test_side_actions_push_the_way_the_sensor_pilot_assumes():
    # Env docstring: action 0 pushes LEFT, 2 pushes RIGHT. The sensor pilot relies on it.
    for action, sign in ((0, -1), (2, +1)):
        env = AveLunarLander()
        obs0, _ = env.reset(seed=3)
        for _ in range(10):
            obs, *_ = env.step(action)
        assert np.sign(obs[2] - obs0[2]) == sign


def test_sensor_pilot_steers_toward_the_pad():
    p = SensorPilot()
    o = np.zeros(9, dtype=np.float32)
    cases = [(0.0, 0.5, 2), (0.0, -0.5, 0), (0.3, 0.35, 1), (0.3, 0.25, 1), (-0.6, 0.8, 2)]
    for x, pad, want in cases:
        o[0], o[8] = x, pad
        assert p.act(o) == want, (x, pad)


def test_noop_pilot():
    assert {NoopPilot(seed=s).act(np.zeros(9)) for s in range(3)} == {1}


def test_laggy_repeat_rate(full_ckpt):
    laggy = LaggyPilot(load_full_pilot(full_ckpt), seed=0)
    laggy.reset(seed=1)
    env = AveLunarLander()
    rng = np.random.default_rng(0)
    asked_before, steps, repeats = 0, 0, 0
    asks = []
    obs, _ = env.reset(seed=0)
    for _ in range(4000):
        prev = laggy.prev
        a = laggy.act(obs + rng.normal(0, 0.3, 9).astype(np.float32))
        asks.append(laggy.n_asked - asked_before)
        asked_before = laggy.n_asked
        if prev is not None:
            steps += 1
            repeats += int(asks[-1] == 0)
            assert asks[-1] == 1 or a == prev  # not asked: the previous action is repeated
    assert asks[0] == 1  # the first step of an episode always asks
    rate = repeats / steps
    assert abs(rate - 0.85) < 3 * np.sqrt(0.85 * 0.15 / steps) + 1e-9, rate


def test_noisy_corruption_rate_and_seeding(full_ckpt):
    full = load_full_pilot(full_ckpt)
    noisy = NoisyPilot(full, seed=0)
    rng = np.random.default_rng(1)
    obs = [rng.normal(0, 0.5, 9).astype(np.float32) for _ in range(2000)]
    noisy.reset(seed=5)
    acts = [noisy.act(o) for o in obs]
    wrong = np.mean([a != full.act(o) for a, o in zip(acts, obs, strict=True)])
    assert abs(wrong - 0.3) < 0.035  # 3.4 sd of 2000 draws
    noisy.reset(seed=5)
    assert [noisy.act(o) for o in obs] == acts  # reset(seed) reseeds its own Generator
    noisy.reset(seed=6)
    assert [noisy.act(o) for o in obs] != acts


def test_full_pilot_is_greedy_argmax(full_ckpt):
    full = load_full_pilot(full_ckpt)
    net = DuelingQNet(9, seed=0)
    o = np.random.default_rng(0).normal(size=9).astype(np.float32)
    assert full.act(o) == int(net(torch.from_numpy(o)[None]).argmax())


def test_make_pilot(full_ckpt):
    assert isinstance(make_pilot("laggy", full_ckpt, 0), LaggyPilot)
    assert isinstance(make_pilot("noisy", full_ckpt, 0), NoisyPilot)
    assert isinstance(make_pilot("full", full_ckpt, 0), FullPilot)
    assert isinstance(make_pilot("noop", None, 0), NoopPilot)
    assert isinstance(make_pilot("sensor", None, 0), SensorPilot)
    with pytest.raises(ValueError):
        make_pilot("laggy", None, 0)
    with pytest.raises(ValueError):
        make_pilot("bogus", full_ckpt, 0)


@pytest.mark.parametrize("name", ["laggy", "noisy", "sensor", "noop"])
def test_each_pilot_queried_exactly_once_per_step(full_ckpt, name):
    base = type(make_pilot(name, full_ckpt, 0))

    class Counting(base):  # the real pilot, counting its queries
        def act(self, obs):
            self.calls += 1
            return super().act(obs)

    args = (load_full_pilot(full_ckpt),) if name in ("laggy", "noisy") else ()
    pilot = Counting(*args, seed=0)
    from study_server.copilot.agent import Copilot

    for copilot in (None, Copilot(seed=0)):
        pilot.calls = 0
        rec = run_copilot_episode(
            AveLunarLander(max_steps=60), pilot, copilot, control_spec(0.5), env_seed=1,
            pilot_seed=2, learn=copilot is not None, learning_starts=10,
        )  # fmt: skip
        assert pilot.calls == rec["steps"]


@pytest.mark.skipif(not SHIPPED_FULL_PILOT.exists(), reason="no shipped full pilot")
def test_shipped_full_pilot_lands():
    from study_server.copilot.checkpoint import load_qnet
    from study_server.copilot.train_pilot import evaluate_solo_pilot

    net, _ = load_qnet(SHIPPED_FULL_PILOT)
    counts = evaluate_solo_pilot(net, 6, seed0=2_000_000)
    assert counts.get("success", 0) >= 1  # 59 % over 100 episodes of up to 1000 steps


def test_full_pilot_epsilon_explores_from_its_own_stream(full_ckpt):
    """epsilon: a uniform random action with that chance, from the full pilot's own generator
    (reseeded with each reset), so the Noisy pilot's noise is the same draw for draw; epsilon 0
    draws nothing at all."""
    rng = np.random.default_rng(1)
    obs = [rng.normal(0, 0.5, 9).astype(np.float32) for _ in range(3000)]
    greedy = load_full_pilot(full_ckpt)
    explorer = load_full_pilot(full_ckpt, epsilon=0.2)
    explorer.reset(seed=7)
    acts = [explorer.act(o) for o in obs]
    # A random action differs from the greedy one 5 times in 6.
    differ = np.mean([a != greedy.act(o) for a, o in zip(acts, obs, strict=True)])
    assert abs(differ - 0.2 * 5 / 6) < 0.03
    explorer.reset(seed=7)
    assert [explorer.act(o) for o in obs] == acts
    before = greedy.rng.bit_generator.state
    [greedy.act(o) for o in obs]
    assert greedy.rng.bit_generator.state == before
    states = []
    for eps in (0.0, 0.5):
        noisy = make_pilot("noisy", full_ckpt, 0, epsilon=eps)
        noisy.reset(seed=3)
        [noisy.act(o) for o in obs]
        states.append(noisy.rng.bit_generator.state)
    assert states[0] == states[1]
