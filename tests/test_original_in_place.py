"""The original code's in-place empowerment rollouts (study_server/lander/in_place.py, issue 14)
pinned against a literal transcription of the original's ``compute_empowerment``
(github.com/yuqingd/ave, ``empowerment_lander/envs/lunar_lander_emp.py`` :479-551, read line by
line in docs/paper.md) run on a twin env: same fields saved and restored, in the same order, with
the same setters, the same draws of the env's RNG; and the clean default, which changes nothing.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from study_server.copilot.episode import ControlSpec, Episode
from study_server.copilot.train import control_spec
from study_server.lander.empowerment import EmpowermentBonus, EmpowermentConfig
from study_server.lander.empowerment_report import dropped
from study_server.lander.env import N_ACTIONS, AveLunarLander
from study_server.lander.in_place import InPlaceBonus
from study_server.original_modes import OriginalModes

torch.set_num_threads(1)
CONFIG = EmpowermentConfig()


def _state(env: AveLunarLander) -> tuple:
    """Everything of the env a rollout can change, exactly (Box2D is float32, read as floats)."""
    bodies = []
    for b in (env.lander, *env.legs):
        p, v = b.position, b.linearVelocity
        bodies.append((p.x, p.y, b.angle, v.x, v.y, b.angularVelocity, b.awake))
    flags = tuple(leg.ground_contact for leg in env.legs)
    counters = (env.steps, env._prev_shaping, env.game_over, env._landed_steps)
    return tuple(bodies), flags, counters, env.np_random.bit_generator.state["state"]


def _transcription(env: AveLunarLander, rng: np.random.Generator) -> tuple[float, list, int]:
    """The original's compute_empowerment, statement by statement, on our env (its ``step`` with
    no bonus hook is the original's fake step). Returns the bonus, the state at the end of the
    last rollout (before its restore) and the number of fake steps taken."""
    n_traj, horizon = CONFIG.n_rollouts, CONFIG.horizon
    x = np.zeros((n_traj, 9))  # :490
    lander = env.lander
    lander_pos = (lander.position.x, lander.position.y)  # :493-496
    lander_ang_vel = lander.angularVelocity
    lander_lin_vel = (lander.linearVelocity.x, lander.linearVelocity.y)
    lander_angle = lander.angle
    leg_pos, leg_joint = [], []  # :498-502
    for leg in env.legs:
        leg_pos.append((leg.position.x, leg.position.y))
        leg_joint.append(leg.joint)
    orig = (env.steps, env._prev_shaping, env.game_over, env._landed_steps)  # :508-511
    fake_steps, last = 0, None
    for n in range(n_traj):  # :513
        for _ in range(horizon):  # :515
            a = int(rng.integers(N_ACTIONS))  # :517, the action space's own generator
            obs, _, terminated, truncated, _ = env.step(a)  # :518
            fake_steps += 1
            if terminated or truncated:  # :519
                break
        x[n, :] = obs  # :522
        last = _state(env)
        for pos, joint, leg in zip(leg_pos, leg_joint, env.legs, strict=True):  # :524-526
            leg.position = pos
            leg.joint = joint
        lander.position = lander_pos  # :531-534
        lander.angularVelocity = lander_ang_vel
        lander.linearVelocity = lander_lin_vel
        lander.angle = lander_angle
        env.steps, env._prev_shaping, env.game_over, env._landed_steps = orig  # :535-538
    return float(np.var(x[:, :2])), last, fake_steps  # :542-543


def _twins(seed: int, actions: list[int]) -> tuple[AveLunarLander, AveLunarLander]:
    envs = []
    for _ in range(2):
        env = AveLunarLander()
        env.reset(seed=seed)
        for a in actions:
            env.step(a)
        envs.append(env)
    return envs[0], envs[1]


def _on_pad(seed: int) -> tuple[AveLunarLander, AveLunarLander]:
    """Twin envs with the lander dropped 30 cm above the pad's centre, legs settled."""
    a, b = _twins(seed, [1] * 20)
    for env in (a, b):
        env.restore(dropped(env.snapshot(), 2.0 * env.pad_chunk))
    return a, b


@pytest.mark.parametrize("where", ["flight", "touchdown"])
def test_in_place_bonus_is_the_originals_partial_restore(where):
    if where == "flight":
        env, twin = _twins(3, [4, 1, 3, 5, 1])
    else:  # step the dropped lander until a leg touches: the rollouts then move the contacts
        env, twin = _on_pad(4)
        for e in (env, twin):
            while not any(leg.ground_contact for leg in e.legs):
                e.step(1)
    before = _state(env)
    assert before == _state(twin)
    bonus = InPlaceBonus(CONFIG, seed=7)
    value = bonus.compute(env)
    expected, last, fake_steps = _transcription(twin, np.random.default_rng(7))
    assert value == expected
    after = _state(env)
    assert after == _state(twin)  # bit for bit the original's restore
    (lander, leg0, leg1), flags, counters, rng_state = after
    # Restored: the lander's pose and velocity, the legs' positions, the counters, game_over.
    assert lander[:6] == before[0][0][:6]
    assert (leg0[:2], leg1[:2]) == (before[0][1][:2], before[0][2][:2])
    assert counters == before[2]
    # Not restored: leg angles and velocities (the last rollout's), the flags, the env's RNG.
    for i in (1, 2):
        assert after[0][i][2:6] == last[0][i][2:6]
        assert after[0][i][2:6] != before[0][i][2:6]
    assert flags == last[1]
    g = copy.deepcopy(twin.np_random)
    g.bit_generator.state = {**g.bit_generator.state, "state": before[3]}
    for _ in range(fake_steps):
        g.uniform(-1.0, 1.0, size=2)  # the two dispersion numbers of each fake step
    assert rng_state == g.bit_generator.state["state"] != before[3]
    if where == "flight":
        assert fake_steps == CONFIG.n_rollouts * CONFIG.horizon
    else:
        assert flags != before[1]  # a rollout lifted or set down a leg, and it stays so


def test_contacts_restored_mode_puts_back_only_the_leg_flags():
    env, twin = _on_pad(4)
    for e in (env, twin):
        while not any(leg.ground_contact for leg in e.legs):
            e.step(1)
    before = _state(env)
    InPlaceBonus(CONFIG, seed=7, restore_contacts=True).compute(env)
    InPlaceBonus(CONFIG, seed=7).compute(twin)
    restored, original = _state(env), _state(twin)
    assert restored[1] == before[1] != original[1]
    assert restored[0] == original[0] and restored[3] == original[3]


def test_the_in_place_bonus_runs_before_the_outcome_test_and_landings_stay_true():
    """In the step, after the physics and before the at-site test (ave:...:378-393): the outcome
    reads the flags the rollouts left, ``info["landed"]`` those of the game's own physics."""
    spec = control_spec(0.7, 0.001, original=OriginalModes(rollouts="in_place_original"))
    differed = 0
    for seed in range(4, 8):
        env, _ = _on_pad(seed)
        bonus = spec.bonus(seed)
        assert isinstance(bonus, InPlaceBonus)
        episode = Episode(env, np.zeros(9, np.float32), None, None, None)
        bonus.start_episode(env)
        assert bonus.calls == 1  # the original's reset is a step with a bonus (:269)
        landed_before = 0
        while not episode.ended:
            step = episode.step(1)
            flags = [leg.ground_contact for leg in env.legs]
            in_flags = env.helipad_x1 <= env.lander.position.x <= env.helipad_x2
            if not env.game_over and abs(step.next_obs[0]) < 1:
                counted = landed_before + 1 if in_flags and all(flags) else 0
                assert env._landed_steps == counted  # the post-rollout flags decided
            landed_before = env._landed_steps
            physics = [bool(step.next_obs[6]), bool(step.next_obs[7])]
            differed += physics != flags
            assert episode.info["landed"] == (env._physics_landed_steps > 3 and not env.game_over)
    assert differed > 0


def test_without_an_in_place_bonus_a_landing_is_a_success():
    successes = 0
    for seed in range(4, 8):
        env, _ = _on_pad(seed)
        rng = np.random.default_rng(seed)
        while True:
            _, _, terminated, truncated, info = env.step(1 if rng.random() < 0.9 else 4)
            assert info["landed"] == (info["outcome"] == "success")
            if terminated or truncated:
                break
        successes += info["outcome"] == "success"
    assert successes > 0


def test_clean_default_is_the_shadow_bonus_and_changes_nothing():
    spec = ControlSpec(alpha=0.7, c_emp=0.001)
    assert spec.original == OriginalModes() and spec.original.is_clean
    assert isinstance(spec.bonus(0), EmpowermentBonus)
    env = AveLunarLander()
    env.reset(seed=1)
    before = _state(env)
    spec.bonus(0).start_episode(env)
    assert env.before_outcome is None and _state(env) == before
