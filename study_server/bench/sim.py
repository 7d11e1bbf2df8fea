"""Bench section ``sim``: env step, empowerment bonus (ours vs the naive original), Box2D alone.

- ``env step``: ``AveLunarLander.step`` on the states of random-play episodes.
- ``empowerment bonus``: ``EmpowermentBonus`` (lean loop on a shadow env) and ``naive_bonus``
  (rollouts on the live env, restored in place: the flawed original) stepped with gymnasium's own
  ``LunarLander.step`` as the original did, and with our leaner ``env.step``, at N=10, T=5,
  on the SAME states in the same run, called alternately so that load from other processes hits
  both alike; the naive one runs on a second env on the same terrain, set to each state first,
  so the game itself stays exact. The note gives the speed-up and the share of settled states
  (where ours uses 10 velocity iterations, see ``empowerment.is_settled``); a row beside it runs
  ours with the stock 180 everywhere. Also both at rest on the pad.
- ``Box2D world.Step``: one physics step alone (the bonus takes 50 of them), in flight (the
  play states without ground contact) and with both legs at rest on the pad.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace

import numpy as np

from study_server.bench import Row, summarize, time_calls
from study_server.lander.empowerment import (
    EmpowermentBonus,
    EmpowermentConfig,
    is_settled,
)
from study_server.lander.env import (
    CHUNK_X,
    LEG_DOWN,
    N_ACTIONS,
    PAD_Y,
    POSITION_ITERATIONS,
    SCALE,
    TIME_STEP,
    VELOCITY_ITERATIONS,
    AveLunarLander,
    H,
    W,
)
from study_server.lander.naive_bonus import naive_bonus
from study_server.lander.snapshot import BodyState, Snapshot

SECTION = "sim"


def moved(snap: Snapshot, x: float, y: float) -> Snapshot:
    """``snap`` with all three bodies shifted so that the lander is at (x, y) m, at rest."""
    dx, dy = x - snap.lander.position[0], y - snap.lander.position[1]

    def shifted(b: BodyState) -> BodyState:
        position = (b.position[0] + dx, b.position[1] + dy)
        return replace(b, position=position, linear_velocity=(0.0, 0.0), angular_velocity=0.0)

    return replace(snap, lander=shifted(snap.lander), legs=tuple(map(shifted, snap.legs)))


def resting_on_pad(env: AveLunarLander) -> Snapshot:
    """The lander at rest (awake) near ``env``'s pad centre, both legs down; ``env`` unchanged.

    Built on a shadow: half a second of free fall lets the legs reach their joint limits, then
    the bodies are put 5 cm above landing height and settle for 40 steps.
    """
    shadow = env.shadow()
    shadow.restore(moved(shadow.snapshot(), W / 2, H * 0.75))
    for _ in range(25):
        shadow.world.Step(TIME_STEP, VELOCITY_ITERATIONS, POSITION_ITERATIONS)
    landing_y = PAD_Y + LEG_DOWN / SCALE + 0.05
    shadow.restore(moved(shadow.snapshot(), CHUNK_X[env.pad_chunk] + 0.5, landing_y))
    for _ in range(40):
        shadow.world.Step(TIME_STEP, VELOCITY_ITERATIONS, POSITION_ITERATIONS)
    snap = shadow.snapshot()
    if not all(snap.leg_contacts) or snap.game_over:
        raise RuntimeError("the constructed landing failed")
    # Awake, as a lander that just landed is (Box2D may already have put this one to sleep).
    awake = [replace(b, awake=True) for b in (snap.lander, *snap.legs)]
    return replace(snap, lander=awake[0], legs=(awake[1], awake[2]))


def _step_alone(shadow: AveLunarLander, snap: Snapshot) -> float:
    shadow.restore(snap)
    t0 = time.perf_counter()
    shadow.world.Step(TIME_STEP, VELOCITY_ITERATIONS, POSITION_ITERATIONS)
    return time.perf_counter() - t0


def measure(cfg) -> list[Row]:
    episodes = 2 if cfg.quick else 12
    reps = 50 if cfg.quick else 400
    config = EmpowermentConfig()
    n, h = config.n_rollouts, config.horizon
    ours = EmpowermentBonus(config, seed=cfg.seed)
    # The same loop with the stock 180 velocity iterations from every state.
    ours_stock = EmpowermentBonus(replace(config, settled_velocity_iterations=180), seed=cfg.seed)
    naive_rng = np.random.default_rng(cfg.seed)

    def naive(live: AveLunarLander) -> float:
        return naive_bonus(live, config, naive_rng, step="gymnasium")

    def naive_env(live: AveLunarLander) -> float:
        return naive_bonus(live, config, naive_rng, step="env")

    pilot = np.random.default_rng(cfg.seed + 1)
    t_env, t_ours, t_naive, t_naive_env, t_flight = [], [], [], [], []
    t_stock, settled = [], []
    for ep in range(episodes):
        env = AveLunarLander()
        env.reset(seed=cfg.seed + ep)
        # The naive bonus's live env: same terrain, set to each state of the game first.
        live = AveLunarLander.from_terrain(env.pad_chunk, env.terrain, seed=cfg.seed + ep)
        probe = env.shadow()  # for world.Step alone
        if ep == 0:  # warm-up, untimed
            for _ in range(5):
                ours(env)
                ours_stock(env)
                naive(live)
                naive_env(live)
        done = False
        while not done:
            snap = env.snapshot()
            live.restore(snap)
            settled.append(is_settled(snap, env.terrain, h))
            calls = [
                (t_ours, ours, env), (t_stock, ours_stock, env),
                (t_naive, naive, live), (t_naive_env, naive_env, live),
            ]  # fmt: skip
            # Alternate the order so that none always runs with a warmer cache.
            for out, fn, arg in calls if len(t_ours) % 2 == 0 else calls[::-1]:
                live.restore(snap)
                t0 = time.perf_counter()
                fn(arg)
                out.append(time.perf_counter() - t0)
            if not any(snap.leg_contacts):
                t_flight.append(_step_alone(probe, snap))
            action = int(pilot.integers(N_ACTIONS))
            t0 = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(action)
            t_env.append(time.perf_counter() - t0)
            done = terminated or truncated

    # At rest on the pad, both legs down: contacts in the solver make the physics slowest.
    env = AveLunarLander()
    env.reset(seed=cfg.seed)
    rest = resting_on_pad(env)
    env.restore(rest)  # a constructed state: this env serves only the benchmark from here
    live = AveLunarLander.from_terrain(env.pad_chunk, env.terrain, seed=cfg.seed)
    probe = env.shadow()
    t_rest_ours = time_calls(lambda: ours(env), reps)
    t_rest_naive = time_calls(lambda: (live.restore(rest), naive(live)), reps)
    t_contact = [_step_alone(probe, rest) for _ in range(reps)]
    if not all(probe.snapshot().leg_contacts):
        raise RuntimeError("the resting state lost its leg contacts")

    # Paired per state (both timed back to back): robust to load that drifts during the run.
    ratio = np.median(np.array(t_naive) / np.array(t_ours))
    ratio_env = np.median(np.array(t_naive_env) / np.array(t_ours))
    ratio_stock = np.median(np.array(t_naive) / np.array(t_stock))
    ratio_rest = np.median(t_rest_naive) / np.median(t_rest_ours)
    floor, floor_rest = 50e3 * np.median(t_flight), 50e3 * np.median(t_contact)
    bound = 1e3 * np.median(t_naive_env) / floor
    play = f"{len(t_ours)} states of {episodes} random-play episodes"
    # Other processes share the cores: say how busy the machine was.
    load = f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    return [
        summarize(SECTION, "env step", t_env, f"{len(t_env)} random-play steps; {load}"),
        summarize(
            SECTION,
            f"empowerment bonus N={n} T={h}, ours (shadow, lean loop)",
            t_ours,
            f"{play}, {100 * np.mean(settled):.0f}% of them settled"
            f" ({config.settled_velocity_iterations} velocity iterations);"
            f" {ratio:.2f}x less than naive with gymnasium's step, {ratio_env:.2f}x less than"
            " naive with our env.step (medians of per-state ratios)",
        ),
        summarize(
            SECTION,
            "empowerment bonus, ours with the stock 180 velocity iterations everywhere",
            t_stock,
            f"same states; {ratio_stock:.2f}x less than naive with gymnasium's step",
        ),
        summarize(
            SECTION,
            "empowerment bonus, naive in place, gymnasium's step (the original)",
            t_naive,
            "same states, alternating",
        ),
        summarize(
            SECTION,
            "empowerment bonus, naive in place, our env.step",
            t_naive_env,
            f"same states; naive env.step / (50 x world.Step) = {bound:.2f}: the most any"
            " loop over Box2D's stock step could gain",
        ),
        summarize(
            SECTION,
            "empowerment bonus at rest on the pad, ours",
            t_rest_ours,
            f"{reps} calls; {ratio_rest:.2f}x less than naive with gymnasium's step (medians)",
        ),
        summarize(SECTION, "empowerment bonus at rest on the pad, naive", t_rest_naive),
        summarize(
            SECTION,
            "Box2D world.Step alone, in flight",
            t_flight,
            f"play states without leg contact; x50 = {floor:.2f} ms, the bonus's physics",
        ),
        summarize(
            SECTION,
            "Box2D world.Step alone, legs in contact",
            t_contact,
            f"at rest on the pad; x50 = {floor_rest:.2f} ms",
        ),
    ]
