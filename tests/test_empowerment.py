"""The empowerment bonus: exact for the game, the right formulas, seeded, true to the physics."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest

from study_server.lander.empowerment import (
    EmpowermentBonus,
    EmpowermentConfig,
    estimate,
    is_settled,
    rollout_final_positions,
)
from study_server.lander.env import (
    LEG_DOWN,
    PAD_Y,
    POSITION_ITERATIONS,
    SCALE,
    TIME_STEP,
    VELOCITY_ITERATIONS,
    AveLunarLander,
    H,
    W,
    apply_engines,
)
from study_server.lander.naive_bonus import naive_bonus


def _play(seed: int, bonus: EmpowermentBonus | None, max_steps: int = 150, landing: bool = False):
    """One seeded episode (random pilot, half noops): every observation, reward, flag and info,
    plus the env RNG's final state. ``landing``: drop from 0.3 m onto the pad and noop
    (contacts, legs and a success)."""
    env = AveLunarLander(max_steps=max_steps)
    pilot = np.random.default_rng(seed + 100)
    obs, info = env.reset(seed=seed)
    record = [(obs.tobytes(), repr(info))]
    if landing:
        for _ in range(20):  # the legs swing to their joint limits in the first steps
            record.append(env.step(1)[0].tobytes())
        snap = env.snapshot()
        dx = 2.0 * env.pad_chunk - snap.lander.position[0]
        dy = PAD_Y + LEG_DOWN / SCALE + 0.3 - snap.lander.position[1]
        env.restore(_moved(snap, dx, dy, (0.0, 0.0), angle=0.0))
    done = False
    while not done:
        if bonus is not None:
            bonus(env)
        action = 1 if landing or pilot.random() < 0.5 else int(pilot.integers(6))
        obs, reward, terminated, truncated, info = env.step(action)
        record.append((obs.tobytes(), reward, terminated, truncated, repr(info)))
        done = terminated or truncated
    return record, env.np_random.bit_generator.state


def _to_metres(p: np.ndarray) -> np.ndarray:
    return np.array([p[0] * W / 2 + W / 2, p[1] * H / 2 + PAD_Y + LEG_DOWN / SCALE])


@pytest.mark.parametrize("estimator", ["pooled", "trace"])
def test_episode_bit_identical_with_and_without_bonus(estimator):
    bonus = EmpowermentBonus(EmpowermentConfig(estimator=estimator), seed=7)
    for seed in (0, 3):
        assert _play(seed, bonus) == _play(seed, None)
    landed, _ = _play(1, bonus, landing=True)
    assert landed[-1][-1].startswith("{'outcome': 'success'")
    assert _play(1, bonus, landing=True) == _play(1, None, landing=True)


def test_naive_in_place_rollouts_change_the_game():
    # The flawed original: same episode, but the bonus is computed in place.
    rng = np.random.default_rng(0)
    env = AveLunarLander(max_steps=60)
    env.reset(seed=0)
    reference, _ = _play(0, None, max_steps=60)
    obs = [env.reset(seed=0)[0].tobytes()]
    pilot = np.random.default_rng(100)
    for _ in range(20):
        naive_bonus(env, EmpowermentConfig(), rng)
        action = 1 if pilot.random() < 0.5 else int(pilot.integers(6))
        obs.append(env.step(action)[0].tobytes())
    assert obs != [r[0] for r in reference[: len(obs)]]


@pytest.mark.parametrize("step", ["gymnasium", "env"])
def test_naive_baselines_step_the_same_physics(step):
    # Both naive baselines (gymnasium's own step on the live world, and our env.step) move the
    # lander like the env does: from a flight state their final positions land near ours.
    env = AveLunarLander()
    env.reset(seed=2)
    for _ in range(15):
        env.step(4)
    ours = EmpowermentBonus(EmpowermentConfig(), seed=0).final_positions(env)
    naive = naive_bonus(env, EmpowermentConfig(estimator="trace"), np.random.default_rng(0), step)
    assert 0 < naive < 10 * estimate(ours, "trace")
    centre = ours.mean(axis=0)
    snap = env.snapshot()
    x = (snap.lander.position[0] - 10) / 10
    assert abs(centre[0] - x) < 0.05  # sanity: ours rolls out from where the lander is


def test_estimators_match_numpy_on_final_positions():
    env = AveLunarLander()
    env.reset(seed=1)
    for _ in range(10):
        env.step(1)
    p = EmpowermentBonus(EmpowermentConfig(), seed=0).final_positions(env)
    assert p.shape == (10, 2) and p.dtype == np.float64
    pooled, trace = estimate(p, "pooled"), estimate(p, "trace")
    assert pooled == pytest.approx(np.var(p.ravel()), rel=1e-12)
    assert trace == pytest.approx(np.var(p[:, 0]) + np.var(p[:, 1]), rel=1e-12)
    # Pooled variance of two equal groups (docs/paper.md): trace / 2 + ((mean_x - mean_y) / 2)^2.
    second = ((p[:, 0].mean() - p[:, 1].mean()) / 2) ** 2
    assert pooled == pytest.approx(trace / 2 + second, rel=1e-9)
    assert second > 0.99 * pooled  # the flaw: position, not diversity, dominates pooled
    # A call returns the estimator on exactly the positions final_positions gives.
    for estimator in ("pooled", "trace"):
        a = EmpowermentBonus(EmpowermentConfig(estimator=estimator), seed=5)
        b = EmpowermentBonus(EmpowermentConfig(estimator=estimator), seed=5)
        assert a(env) == estimate(b.final_positions(env), estimator)


def test_final_positions_are_observation_units():
    env = AveLunarLander()
    env.reset(seed=2)
    obs, *_ = env.step(1)
    # At a state that is already over no step is taken: every rollout ends where the lander is.
    snap = replace(env.snapshot(), game_over=True)
    p = EmpowermentBonus(EmpowermentConfig(), seed=0).final_positions(env, snap)
    np.testing.assert_allclose(p, np.tile(obs[:2], (10, 1)), rtol=0, atol=1e-6)
    assert estimate(p, "trace") < 1e-25  # zero up to rounding


def test_seeded_determinism():
    def bonuses(seed):
        bonus, env, out = EmpowermentBonus(EmpowermentConfig(), seed), AveLunarLander(), []
        env.reset(seed=4)
        for _ in range(15):
            out.append(bonus(env))
            env.step(4)
        return out

    assert bonuses(11) == bonuses(11)
    assert bonuses(11) != bonuses(12)


def test_bonus_positive_in_flight():
    env = AveLunarLander()
    env.reset(seed=5)
    pooled = EmpowermentBonus(EmpowermentConfig(estimator="pooled"), seed=0)
    trace = EmpowermentBonus(EmpowermentConfig(estimator="trace"), seed=0)
    for _ in range(5):
        env.step(1)
        assert not any(env.snapshot().leg_contacts)
        assert pooled(env) > 0
        assert 1e-7 < trace(env) < 1e-2


def test_shadow_follows_the_terrain():
    env = AveLunarLander()
    bonus = EmpowermentBonus(EmpowermentConfig(), seed=0)
    env.reset(seed=0)
    bonus(env)
    first = bonus.shadow
    assert first.terrain == env.terrain and first.pad_chunk == env.pad_chunk
    env.step(1)
    bonus(env)
    assert bonus.shadow is first  # same episode: kept
    env.reset(seed=1)  # a new terrain
    assert env.terrain != first.terrain
    bonus(env)
    assert bonus.shadow is not first
    assert bonus.shadow.terrain == env.terrain and bonus.shadow.pad_chunk == env.pad_chunk
    # A recorded (pad_chunk, terrain) pair names the same terrain as the env.
    second = bonus.shadow
    bonus.from_snapshot((env.pad_chunk, list(env.terrain)), env.snapshot())
    assert bonus.shadow is second


def test_from_snapshot_on_a_fresh_bonus_close_to_live():
    # A later computation from recorded data: same RNG draws, a fresh shadow. In flight the
    # shadow's history does not matter, so the values agree to rounding.
    env = AveLunarLander()
    env.reset(seed=6)
    live = EmpowermentBonus(EmpowermentConfig(estimator="trace"), seed=3)
    snaps, values = [], []
    for _ in range(8):
        env.step(0)
        snaps.append(env.snapshot())
        values.append(live(env))
    terrain = (env.pad_chunk, list(env.terrain))
    later = EmpowermentBonus(EmpowermentConfig(estimator="trace"), seed=3)
    np.testing.assert_allclose([later.from_snapshot(terrain, s) for s in snaps], values, rtol=1e-6)


def test_shadow_rollout_matches_the_real_continuation_in_flight():
    """Same start, actions and dispersion: the shadow lands where the real env goes (in flight:
    contacts in the rollout make Box2D's hidden warm-start state matter, see the docs)."""
    rng = np.random.default_rng(0)
    bonus = EmpowermentBonus(EmpowermentConfig(), seed=0)
    worst, n = 0.0, 0
    for seed in range(3):
        env = AveLunarLander()
        env.reset(seed=seed)
        for _ in range(6):
            env.step(int(rng.integers(6)))
        for _ in range(6):
            bonus(env)  # the shadow as used in play: warm from earlier calls
            snap = env.snapshot()
            actions = rng.integers(6, size=(1, 5))
            # The env's next five dispersion pairs, read from a copy of its RNG.
            g = copy.deepcopy(env.np_random)
            dispersion = np.array([[g.uniform(-1.0, 1.0, size=2) / SCALE for _ in range(5)]])
            shadow_end = rollout_final_positions(bonus.shadow, snap, actions, dispersion)[0]
            for a in actions[0]:
                _, _, terminated, truncated, _ = env.step(int(a))
                assert not (terminated or truncated)
                assert not any(env.snapshot().leg_contacts)
            real_end = np.array(env.lander.position)
            worst = max(worst, float(np.abs(_to_metres(shadow_end) - real_end).max()))
            n += 1
    assert n == 18
    assert worst < 1e-5  # metres; measured: 0 in most cases, a few 1e-6


def _moved(snap, dx: float, dy: float, velocity: tuple[float, float], angle: float | None = None):
    """``snap`` with all three bodies shifted by (dx, dy) m and moving at ``velocity``."""

    def shifted(b):
        position = (b.position[0] + dx, b.position[1] + dy)
        return replace(b, position=position, linear_velocity=velocity, angular_velocity=0.0)

    lander = shifted(snap.lander)
    if angle is not None:
        lander = replace(lander, angle=angle)
    return replace(snap, lander=lander, legs=tuple(map(shifted, snap.legs)))


def test_rollout_stops_off_screen():
    env = AveLunarLander()
    env.reset(seed=0)
    env.step(1)
    snap = env.snapshot()
    # 5 cm from the right edge, flying right at 5 m/s (10 cm per step): off screen after step 1.
    edge = _moved(snap, W - 0.05 - snap.lander.position[0], 0.0, (5.0, 0.0))
    p = EmpowermentBonus(EmpowermentConfig(), seed=0).final_positions(env, edge)
    assert np.all(p[:, 0] >= 1.0) and np.all(p[:, 0] < 1.01)  # five steps would reach 1.045


def test_rollout_stops_at_crash():
    env = AveLunarLander()
    env.reset(seed=0)
    env.step(1)
    snap = env.snapshot()
    # Upside down, 1 m above the pad, falling and drifting: the body hits the ground.
    dy = env.terrain[env.pad_chunk][1] + 1.0 - snap.lander.position[1]
    dx = 2.0 * env.pad_chunk - snap.lander.position[0]
    dive = _moved(snap, dx, dy, (3.0, -15.0), angle=np.pi)
    noop, still = np.ones((1, 5), dtype=np.int64), np.zeros((1, 5, 2))
    end = rollout_final_positions(env.shadow(), dive, noop, still)[0]
    manual = env.shadow()
    manual.restore(dive)
    steps = 0
    while not manual.game_over:
        manual.world.Step(1.0 / 50, 180, 60)
        steps += 1
    assert 1 <= steps < 5
    np.testing.assert_allclose(_to_metres(end), np.array(manual.lander.position), atol=1e-9)
    for _ in range(5 - steps):
        manual.world.Step(1.0 / 50, 180, 60)
    assert np.abs(_to_metres(end) - np.array(manual.lander.position)).max() > 1e-3


def test_config_is_validated():
    with pytest.raises(ValueError):
        EmpowermentConfig(estimator="variance")
    with pytest.raises(ValueError):
        EmpowermentConfig(n_rollouts=1)
    with pytest.raises(ValueError):
        EmpowermentConfig(horizon=0)
    with pytest.raises(ValueError, match="settled_velocity_iterations"):
        EmpowermentConfig(settled_velocity_iterations=0)


def _play_states(episodes: int, seed: int = 0):
    """(env, snapshot) of every state of random-play episodes (half noops, to fall slowly)."""
    rng = np.random.default_rng(seed)
    out = []
    for ep in range(episodes):
        env = AveLunarLander()
        env.reset(seed=seed + ep)
        done = False
        while not done:
            out.append((env, env.snapshot()))
            action = 1 if rng.random() < 0.5 else int(rng.integers(6))
            _, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    return out


def test_settled_rollouts_match_the_stock_physics():
    """From settled states the fast path lands where 180 velocity iterations land, to the 2e-6 m
    that rollouts scatter by anyway; with a single iteration it would not."""
    states = _play_states(4)
    settled = [is_settled(snap, env.terrain, 5) for env, snap in states]
    assert 0.4 < np.mean(settled) < 0.95  # the fast path is the common case, not the only one
    worst = {}
    for iters in (10, 1):
        fast = EmpowermentBonus(EmpowermentConfig(settled_velocity_iterations=iters), seed=3)
        stock = EmpowermentBonus(EmpowermentConfig(settled_velocity_iterations=180), seed=3)
        errors = []
        for (env, snap), s in zip(states, settled, strict=True):
            a = fast.final_positions(env, snap)
            b = stock.final_positions(env, snap)
            if s:
                errors.append(np.abs(_to_metres(a.T) - _to_metres(b.T)).max())
        worst[iters] = max(errors)
    assert worst[10] < 1e-5  # metres; measured 1.9e-6
    assert worst[1] > 1e-4  # one iteration does not solve the joints: the setting is used


def test_settled_states_never_reach_the_ground():
    """The clearance test is conservative: stock rollouts with full-power random actions from
    settled states never touch the ground (the env's own contact listener watches)."""
    rng = np.random.default_rng(1)
    checked = 0
    for env, snap in _play_states(3, seed=10):
        if not is_settled(snap, env.terrain, 5):
            continue
        shadow = env.shadow()  # with the env's contact listener
        for _ in range(3):
            shadow.restore(snap)
            for a in rng.integers(6, size=5):
                shadow.step(int(a))
                assert not shadow.game_over
                assert not any(leg.ground_contact for leg in shadow.legs)
        checked += 1
    assert checked > 100


def test_not_settled_while_legs_swing_or_near_the_ground():
    env = AveLunarLander()
    env.reset(seed=0)
    assert not is_settled(env.snapshot(), env.terrain, 5)  # legs swing out after the reset
    for _ in range(40):
        env.step(1)
    snap = env.snapshot()
    assert is_settled(snap, env.terrain, 5)
    # The same lander 1 m above the pad, falling at 2 m/s: a leg may touch within 5 steps.
    dy = PAD_Y + 1.0 - snap.lander.position[1]
    assert not is_settled(_moved(snap, 0.0, dy, (0.0, -2.0)), env.terrain, 5)
    # Still settled 4 m up, a long horizon is not.
    high = _moved(snap, 0.0, PAD_Y + 6.0 - snap.lander.position[1], (0.0, -2.0))
    assert is_settled(high, env.terrain, 5)
    assert not is_settled(high, env.terrain, 50)


def test_polled_crash_matches_the_contact_listener():
    """The rollouts poll the lander's contacts; the env's listener sets game_over on the same
    step (falling states of many episodes, stock iterations on both)."""
    rng = np.random.default_rng(2)
    compared = crashed = 0
    for seed in range(6):
        env = AveLunarLander()
        env.reset(seed=seed)
        done = False
        while not done:
            snap = env.snapshot()
            if snap.lander.position[1] < PAD_Y + 2.0 and not snap.game_over:
                actions = rng.integers(6, size=(1, 5))
                dispersion = rng.uniform(-1.0, 1.0, size=(1, 5, 2)) / SCALE
                polled = AveLunarLander.from_terrain(env.pad_chunk, env.terrain)
                polled.world.contactListener = None
                end = rollout_final_positions(polled, snap, actions, dispersion)[0]
                listened = AveLunarLander.from_terrain(env.pad_chunk, env.terrain)
                listened.restore(snap)
                for a, (d0, d1) in zip(actions[0], dispersion[0], strict=True):
                    if listened.game_over:
                        break
                    apply_engines(listened.lander, int(a), d0, d1)
                    listened.world.Step(TIME_STEP, VELOCITY_ITERATIONS, POSITION_ITERATIONS)
                crashed += listened.game_over
                ref = np.array(listened.lander.position)
                np.testing.assert_allclose(_to_metres(end), ref, rtol=0, atol=1e-9)
                compared += 1
            action = 1 if rng.random() < 0.7 else int(rng.integers(6))
            _, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    assert compared > 50 and crashed > 3
