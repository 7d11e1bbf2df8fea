"""The AvE Lunar Lander against its spec (the env's module docstring), rule by rule.

Most rules are checked on constructed states: bodies placed with ``restore`` of a snapshot, a
lander settled on the ground on a shadow first, or a flat terrain built with ``from_terrain``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d.lunar_lander import LunarLander
from gymnasium.utils.env_checker import check_env

from study_server.lander import ENV_ID
from study_server.lander.env import (
    CHUNK_X,
    CHUNKS,
    FPS,
    LEG_DOWN,
    PAD_Y,
    POSITION_ITERATIONS,
    SCALE,
    TIME_STEP,
    VELOCITY_ITERATIONS,
    AveLunarLander,
    H,
    Snapshot,
    W,
    action_to_engines,
)

FLAT = [(x, 0.99 * PAD_Y) for x in CHUNK_X]  # a constructed terrain: flat everywhere


def _phi(obs: np.ndarray, solo: bool = False) -> float:
    """The spec's shaping potential, written out independently of the env."""
    o = obs.astype(np.float64)
    phi = -100 * math.sqrt(o[2] ** 2 + o[3] ** 2) - 100 * abs(o[4]) + 10 * o[6] + 10 * o[7]
    if solo:
        phi -= 100 * math.sqrt((o[0] - o[8]) ** 2 + o[1] ** 2)
    return phi


def _placed(snap: Snapshot, x: float, y: float, velocity=(0.0, 0.0), angle=None) -> Snapshot:
    """``snap`` with the three bodies moved together so that the lander is at (x, y) m."""
    dx, dy = x - snap.lander.position[0], y - snap.lander.position[1]

    def moved(b):
        position = (b.position[0] + dx, b.position[1] + dy)
        return replace(b, position=position, linear_velocity=velocity, angular_velocity=0.0)

    lander = moved(snap.lander) if angle is None else replace(moved(snap.lander), angle=angle)
    return replace(snap, lander=lander, legs=tuple(map(moved, snap.legs)))


def _physics(env: AveLunarLander, steps: int) -> None:
    for _ in range(steps):
        env.world.Step(TIME_STEP, VELOCITY_ITERATIONS, POSITION_ITERATIONS)


def _at_rest(env: AveLunarLander, x: float) -> Snapshot:
    """The lander at rest (awake, both legs down) at ``x`` on ``env``'s terrain.

    Settled on a shadow: half a second of free fall swings the legs to their joint limits, then
    the bodies are put 5 cm above landing height and left to settle for 40 steps.
    """
    shadow = env.shadow()
    shadow.restore(_placed(shadow.snapshot(), W / 2, 0.75 * H))
    _physics(shadow, 25)
    ground = float(np.interp(x, [p[0] for p in env.terrain], [p[1] for p in env.terrain]))
    shadow.restore(_placed(shadow.snapshot(), x, ground + LEG_DOWN / SCALE + 0.05))
    _physics(shadow, 40)
    snap = shadow.snapshot()
    assert all(snap.leg_contacts) and not snap.game_over
    assert max(map(abs, snap.lander.linear_velocity)) < 0.01
    # Woken (Box2D may have put it to sleep already): it sleeps again after half a second.
    awake = [replace(b, awake=True) for b in (snap.lander, *snap.legs)]
    return replace(snap, lander=awake[0], legs=tuple(awake[1:]))


def _run(env: AveLunarLander, action: int = 1, limit: int = 300):
    """Step ``action`` until the episode ends: the list of (obs, reward, term, trunc, info)."""
    out = []
    for _ in range(limit):
        out.append(env.step(action))
        if out[-1][2] or out[-1][3]:
            return out
    raise AssertionError("the episode did not end")


# ---- terrain and pad ----
def test_pad_chunk_from_the_seeded_rng():
    chunks = set()
    for seed in range(30):
        env = AveLunarLander()
        obs, info = env.reset(seed=seed)
        c = env.pad_chunk
        chunks.add(c)
        assert 1 <= c <= 9 and info["pad_chunk"] == c
        assert obs[8] == np.float32((2 * c - 10) / 10)
        assert (env.helipad_x1, env.helipad_x2) == (CHUNK_X[c - 1], CHUNK_X[c + 1])
        assert env.helipad_x2 - env.helipad_x1 == pytest.approx(4.0)
        assert len(env.terrain) == CHUNKS
        for i in (c - 1, c, c + 1):  # the pad is flat, at 0.99 H/4 after smoothing
            assert env.terrain[i][1] == pytest.approx(0.99 * PAD_Y, rel=1e-12)
    assert len(chunks) >= 6


def test_same_seed_same_pad_and_trajectory():
    def episode(seed):
        env, rng = AveLunarLander(), np.random.default_rng(1)
        obs, _ = env.reset(seed=seed)
        trace = [obs.tobytes(), env.pad_chunk, tuple(env.terrain)]
        done = False
        while not done:
            obs, reward, term, trunc, info = env.step(int(rng.integers(6)))
            trace.append((obs.tobytes(), reward, term, trunc, repr(info)))
            done = term or trunc
        return trace

    assert episode(3) == episode(3)
    assert episode(3)[2] != episode(4)[2]
    # An unseeded reset continues the seeded stream (gymnasium semantics).
    a, b = AveLunarLander(), AveLunarLander()
    a.reset(seed=5)
    b.reset(seed=5)
    a.reset()
    b.reset()
    assert a.pad_chunk == b.pad_chunk and a.terrain == b.terrain


# ---- observation ----
def test_observation_formulas():
    env = AveLunarLander()
    env.reset(seed=0)
    obs, *_ = env.step(4)
    pos, vel = env.lander.position, env.lander.linearVelocity
    expected = [
        (pos.x - W / 2) / (W / 2),
        (pos.y - (PAD_Y + LEG_DOWN / SCALE)) / (H / 2),
        vel.x * (W / 2) / FPS,
        vel.y * (H / 2) / FPS,
        env.lander.angle,
        20.0 * env.lander.angularVelocity / FPS,
        0.0,
        0.0,
        (2 * env.pad_chunk - 10) / 10,
    ]
    np.testing.assert_array_equal(obs, np.array(expected, dtype=np.float32))
    assert obs.dtype == np.float32 and obs.shape == (9,)


# ---- actions ----
@pytest.mark.parametrize("action", range(6))
def test_action_engines_powers_and_fuel(action):
    env = AveLunarLander()
    obs0, _ = env.reset(seed=2)
    obs, reward, *_, info = env.step(action)
    main_on, side = action >= 3, action % 3
    assert info["main_power"] == (0.875 if main_on else 0.0)
    assert info["side_power"] == (0.0 if side == 1 else 0.75)
    fuel = 0.3 * info["main_power"] + 0.03 * info["side_power"]
    assert reward == pytest.approx(_phi(obs) - _phi(obs0) - fuel, abs=1e-9)
    assert action_to_engines(action) == (
        0.75 if main_on else -0.75,
        (-0.75, 0.0, 0.75)[side],
    )


@pytest.mark.parametrize("action", range(6))
def test_actions_move_the_lander_like_the_stock_continuous_engines(action):
    # gymnasium's own continuous LunarLander.step, driven with the (main, side) command of the
    # action, on a twin world (same seed, same history, same RNG state) moves the lander the same.
    ours, twin = AveLunarLander(), AveLunarLander()
    for env in (ours, twin):
        env.reset(seed=3)
        env.step(2)
    stock = LunarLander(continuous=True)
    stock.reset(seed=0)
    stock.world, stock.lander, stock.legs = twin.world, twin.lander, twin.legs
    stock.np_random = twin.np_random
    ours.step(action)
    stock.step(np.array(action_to_engines(action)))
    a, b = ours.snapshot(), twin.snapshot()
    np.testing.assert_allclose(a.lander.linear_velocity, b.lander.linear_velocity, atol=1e-12)
    np.testing.assert_allclose(a.lander.position, b.lander.position, atol=1e-12)
    assert a.lander.angular_velocity == pytest.approx(b.lander.angular_velocity, abs=1e-12)
    assert ours.np_random.bit_generator.state == twin.np_random.bit_generator.state


def test_side_engine_directions():
    def after(action):
        env = _fresh(AveLunarLander())  # same seed: the same engine dispersion for each action
        env.restore(_placed(env.snapshot(), W / 2, 0.75 * H, angle=0.0))
        env.step(action)
        return env.lander.linearVelocity.x, env.lander.angularVelocity

    (vx0, w0), (vx1, w1), (vx2, w2) = after(0), after(1), after(2)
    assert vx0 < vx1 < vx2  # 0 pushes left, 2 pushes right
    assert w0 > w1 > w2  # 0 turns counter-clockwise (positive angle), 2 clockwise


def _fresh(env: AveLunarLander, seed: int = 0) -> AveLunarLander:
    env.reset(seed=seed)
    _physics(env, 25)  # legs at their joint limits
    return env


# ---- shaping ----
def test_solo_shaping_differs_by_the_pad_distance_term():
    solo, copilot = AveLunarLander(solo=True), AveLunarLander(solo=False)
    o_solo, _ = solo.reset(seed=4)
    o_cop, _ = copilot.reset(seed=4)
    rng = np.random.default_rng(0)
    prev = o_solo
    for _ in range(60):
        action = int(rng.integers(6))
        o_solo, r_solo, term, trunc, _ = solo.step(action)
        o_cop, r_cop, *_ = copilot.step(action)
        assert o_solo.tobytes() == o_cop.tobytes()  # the same physics
        if term or trunc:
            break
        pad_term = (_phi(o_solo, True) - _phi(o_solo)) - (_phi(prev, True) - _phi(prev))
        assert r_solo - r_cop == pytest.approx(pad_term, abs=1e-9)
        prev = o_solo


# ---- episode end ----
def test_at_rest_on_the_pad_succeeds_on_the_fourth_step():
    env = AveLunarLander()
    env.reset(seed=1)
    x = CHUNK_X[env.pad_chunk] + 0.7  # inside the flags, off centre
    env.restore(_at_rest(env, x))
    results = [env.step(1) for _ in range(4)]
    assert [r[4]["outcome"] for r in results] == [None, None, None, "success"]
    assert [r[2] for r in results] == [False, False, False, True]
    assert results[-1][1] == 100.0 and not results[-1][3]
    assert all(r[0][6] == 1.0 and r[0][7] == 1.0 for r in results)


def test_at_rest_off_the_flags_never_succeeds_and_keeps_shaped_reward_asleep():
    env = AveLunarLander.from_terrain(5, FLAT, seed=0)  # flat: the lander can rest off the pad
    x = env.helipad_x2 + 1.5
    env.restore(_at_rest(env, x))
    steps = _run(env)
    outcomes = [s[4]["outcome"] for s in steps]
    assert outcomes[:-1] == [None] * (len(steps) - 1) and outcomes[-1] == "asleep_off_pad"
    assert len(steps) > 4  # it did not succeed on the 4th step
    (obs_prev, *_), (obs, reward, term, trunc, _) = steps[-2], steps[-1]
    assert term and not trunc and not env.lander.awake
    assert reward == pytest.approx(_phi(obs) - _phi(obs_prev), abs=1e-9)  # not +-100
    assert abs(reward) < 1.0


def test_body_contact_is_a_crash():
    env = _fresh(AveLunarLander())
    ground = env.terrain[env.pad_chunk][1]
    # Upside down above the pad, falling: the lander body hits the ground.
    env.restore(_placed(env.snapshot(), CHUNK_X[env.pad_chunk], ground + 1.0, (0, -5), math.pi))
    steps = _run(env)
    obs, reward, term, trunc, info = steps[-1]
    assert info["outcome"] == "crash" and env.game_over
    assert reward == -100.0 and term and not trunc


def test_legs_touching_is_no_crash():
    env = AveLunarLander()
    env.reset(seed=1)
    env.restore(_at_rest(env, CHUNK_X[env.pad_chunk]))
    obs, reward, term, trunc, info = env.step(1)
    assert obs[6] == obs[7] == 1.0 and info["outcome"] is None and not env.game_over


@pytest.mark.parametrize("side", [-1, 1])
def test_leaving_the_screen_is_off_screen(side):
    env = _fresh(AveLunarLander())
    x = W / 2 + side * (W / 2 - 0.05)
    env.restore(_placed(env.snapshot(), x, 0.75 * H, (side * 5.0, 0.0)))
    obs, reward, term, trunc, info = env.step(1)
    assert abs(obs[0]) >= 1.0 and info["outcome"] == "off_screen"
    assert reward == -100.0 and term and not trunc


def test_max_steps_is_a_timeout():
    env = AveLunarLander(max_steps=3)
    env.reset(seed=0)
    steps = [env.step(1) for _ in range(3)]
    assert [s[4]["outcome"] for s in steps] == [None, None, "timeout"]
    assert [s[4]["steps"] for s in steps] == [1, 2, 3]
    obs, reward, term, trunc, _ = steps[-1]
    assert trunc and not term and reward == -100.0
    assert not steps[0][2] and not steps[0][3]


def test_reset_info_and_step_info():
    env = AveLunarLander()
    obs, info = env.reset(seed=0)
    assert info == {"pad_chunk": env.pad_chunk, "outcome": None, "steps": 0}
    assert env.observation_space.contains(obs)
    *_, info = env.step(4)
    assert set(info) == {"outcome", "pad_chunk", "steps", "main_power", "side_power", "landed"}
    with pytest.raises(ValueError):
        env.step(6)
    with pytest.raises(RuntimeError):
        AveLunarLander().step(1)


# ---- shadow copies ----
def test_shadow_and_from_terrain():
    env = AveLunarLander()
    env.reset(seed=8)
    shadow = env.shadow()
    assert shadow.terrain == env.terrain and shadow.pad_chunk == env.pad_chunk
    assert shadow.world is not env.world
    shadow.restore(env.snapshot())
    assert shadow.snapshot() == env.snapshot()
    with pytest.raises(RuntimeError):
        AveLunarLander().shadow()
    with pytest.raises(ValueError):
        AveLunarLander.from_terrain(0, env.terrain)
    with pytest.raises(ValueError):
        AveLunarLander.from_terrain(5, env.terrain[:-1])


# ---- gymnasium ----
def test_gymnasium_check_env():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(AveLunarLander(), skip_render_check=True)


def test_gymnasium_make():
    env = gym.make(ENV_ID, solo=True, max_steps=500)
    obs, info = env.reset(seed=0)
    assert obs.shape == (9,) and env.unwrapped.solo and env.unwrapped.max_steps == 500
    obs, reward, term, trunc, info = env.step(env.action_space.sample())
    assert isinstance(reward, float) and info["outcome"] is None
    env.close()
