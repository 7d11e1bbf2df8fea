"""The empowerment bonus's measurements quoted in ``lander/empowerment.py``'s docstring and
``docs/empowerment.md``: ``python -m study_server.lander.empowerment_report`` prints the pooled
against the trace estimator on the same rollouts, and how far shadow rollouts land from the real
continuation."""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import numpy as np

from study_server.lander.empowerment import (
    _X0,
    _X_HALF,
    _Y0,
    _Y_HALF,
    EmpowermentBonus,
    EmpowermentConfig,
    estimate,
    rollout_final_positions,
)
from study_server.lander.env import LEG_DOWN, N_ACTIONS, PAD_Y, SCALE, AveLunarLander, Snapshot


def _seeds(seed: int, episodes: int) -> str:
    return f"seeds {seed}..{seed + episodes - 1}"


def _magnitudes(episodes: int = 10, seed: int = 0) -> None:
    """Print pooled vs trace on the same rollouts from the states of random and noop play."""
    config = EmpowermentConfig()
    seeds = _seeds(seed, episodes)
    print(f"N={config.n_rollouts} T={config.horizon}; {episodes} episodes per play, {seeds}")
    print("both estimators on the same rollouts from every state")
    header = ("play", "states", "pooled median (p10..p90)", "trace median (p10..p90)")
    header += ("pooled / trace, median", "position term / pooled, median")
    print("| " + " | ".join(header) + " |")
    print("|---|---|---|---|---|---|")
    for play in ("random", "noop"):
        bonus = EmpowermentBonus(config, seed)
        pilot = np.random.default_rng(seed)
        rows = []
        for ep in range(episodes):
            env = AveLunarLander()
            env.reset(seed=seed + ep)
            done = False
            while not done:
                p = bonus.final_positions(env)
                pooled, trace = estimate(p, "pooled"), estimate(p, "trace")
                position_term = ((p[:, 0].mean() - p[:, 1].mean()) / 2) ** 2
                if not math.isclose(pooled, trace / 2 + position_term, rel_tol=1e-9):
                    raise AssertionError("the decomposition of the pooled variance failed")
                rows.append((pooled, trace, position_term))
                action = int(pilot.integers(N_ACTIONS)) if play == "random" else 1
                _, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
        pooled, trace, position_term = np.array(rows).T
        flying = trace > 0  # a rollout set from a finished state has no spread

        def q(a: np.ndarray) -> str:
            lo, med, hi = np.percentile(a, [10, 50, 90])
            return f"{med:.2g} ({lo:.2g}..{hi:.2g})"

        ratio = np.median(pooled[flying] / trace[flying])
        share = np.median(position_term / pooled)
        cells = (play, str(len(rows)), q(pooled), q(trace), f"{ratio:.2g}", f"{100 * share:.3f}%")
        print("| " + " | ".join(cells) + " |")


def _agreement(episodes: int = 10, seed: int = 0) -> None:
    """Print how far shadow rollouts land from the real continuation (same actions, dispersion).

    Three kinds of play in chunks of T steps: random actions; noops with a random action one time
    in five (falls onto the terrain); the same from a lander put 30 cm above the pad (touches
    down, slides, lands). Before each chunk a shadow rollout (warm, as in play) predicts where the
    chunk's actions take the lander; the real env then takes them.
    """
    config = EmpowermentConfig()
    bonus = EmpowermentBonus(config, seed)
    pilot = np.random.default_rng(seed)
    kinds = ("flight", "leg contact", "crash or off screen")
    errors: dict[str, list[float]] = {kind: [] for kind in kinds}
    for play in ("random", "falling", "landing"):
        for ep in range(episodes):
            env = AveLunarLander()
            env.reset(seed=seed + ep)
            if play == "landing":
                for _ in range(20):  # the legs swing to their joint limits first
                    env.step(1)
                env.restore(dropped(env.snapshot(), 2.0 * env.pad_chunk + pilot.uniform(-2, 2)))
            done = False
            while not done:
                bonus(env)
                snap = env.snapshot()
                actions = pilot.integers(N_ACTIONS, size=(1, config.horizon))
                if play != "random":
                    actions[pilot.random(actions.shape) < 0.8] = 1
                g = copy.deepcopy(env.np_random)  # the env's next dispersion numbers
                dispersion = np.array([[g.uniform(-1.0, 1.0, size=2) / SCALE for _ in actions[0]]])
                x, y = rollout_final_positions(bonus.shadow_for(env), snap, actions, dispersion)[0]
                touched, outcome = any(snap.leg_contacts), None
                for a in actions[0]:
                    _, _, terminated, truncated, info = env.step(int(a))
                    touched = touched or any(env.snapshot().leg_contacts)
                    done, outcome = terminated or truncated, info["outcome"]
                    if done:
                        break
                if outcome in ("success", "asleep_off_pad", "timeout"):
                    continue  # the game stops here, a rollout goes on (see the module docstring)
                p = env.lander.position
                error = max(abs(x * _X_HALF + _X0 - p.x), abs(y * _Y_HALF + _Y0 - p.y))
                errors[kinds[2] if done else kinds[1] if touched else kinds[0]].append(error)
    seeds = _seeds(seed, episodes)
    print(f"shadow vs real continuation (metres), 3 x {episodes} episodes, {seeds}")
    print("| rollouts | n | median | p90 | max |")
    print("|---|---|---|---|---|")
    for kind, e in errors.items():
        med, p90, top = np.median(e), np.percentile(e, 90), np.max(e)
        print(f"| {kind} | {len(e)} | {med:.1g} | {p90:.1g} | {top:.1g} |")


def dropped(snap: Snapshot, x: float) -> Snapshot:
    """``snap``'s three bodies moved together to 30 cm above landing height at ``x``, at rest."""
    dx = x - snap.lander.position[0]
    dy = PAD_Y + LEG_DOWN / SCALE + 0.3 - snap.lander.position[1]

    def moved(b):
        position = (b.position[0] + dx, b.position[1] + dy)
        return replace(b, position=position, linear_velocity=(0.0, 0.0), angular_velocity=0.0)

    lander = replace(moved(snap.lander), angle=0.0)
    return replace(snap, lander=lander, legs=(moved(snap.legs[0]), moved(snap.legs[1])))


if __name__ == "__main__":
    _magnitudes()
    _agreement()
