"""The empowerment bonus of AvE (Du et al. 2020, Algorithm 1), computed exactly and fast.

From the game's current state, roll out ``n_rollouts`` (N, default 10) trajectories of
``horizon`` (T, default 5) uniformly random actions (``Discrete(6)``), collect the N final
lander positions and return their variance. The copilot's reward is then ``r + c_emp * bonus``.

## Positions: observation units
The final positions are the observation's x and y (indices 0 and 1, normalised: x relative to
the screen centre in half-widths, y relative to the pad height in half-heights), as in the
paper's code, which took them from the normalised state. They are computed in float64 with the
observation's formulas (the observation itself is float32). Metres would scale ``trace`` by
about 100 in x and 44 in y.

## Estimators (``EmpowermentConfig.estimator``)
- ``pooled`` (paper-literal): ``np.var`` of the flattened N x 2 array of final (x, y).
- ``trace``: ``var_x + var_y`` (population variances): the spread of the final positions, the
  diversity of reachable states that the paper means.

The pooled variance of the 2N numbers decomposes as
``pooled = (var_x + var_y) / 2 + ((mean_x - mean_y) / 2) ** 2`` (derived in ``docs/paper.md``):
the second term measures where the lander is (its x against its height), not how far it can get.
Measured on the same rollouts from every state of 10 random-play and 10 noop episodes
(``python -m study_server.lander.empowerment_report``: N=10, T=5, seeds 0..9;
``docs/empowerment.md``):

| play   | states | pooled: median (p10..p90) | trace: median (p10..p90)   | pooled / trace |
|--------|--------|---------------------------|----------------------------|----------------|
| random | 1142   | 0.44 (0.074..0.79)        | 1.0e-05 (4.9e-06..1.8e-05) | 3.8e4          |
| noop   | 805    | 0.23 (0.010..0.52)        | 1.1e-05 (5.2e-06..1.9e-05) | 2.2e4          |

(pooled / trace: median of the per-state ratio.) The position term is 99.998-99.999% of
``pooled`` (median over states). So ``trace`` is four to five orders of magnitude smaller and a
``trace`` run needs its own ``c_emp``: about 20-40 gives the typical size that ``pooled`` has with
the study's 0.001, but the two signals differ (``pooled`` follows the lander's position), so
sweep it rather than convert it.

## Exactness: a shadow env
The rollouts never touch the game: they run on a *shadow* env (``AveLunarLander.shadow()``: same
terrain and pad, its own Box2D world) whose three bodies and contact flags are set from
``env.snapshot()`` before every rollout. The game's world, its RNG and its bookkeeping are only
read, so an episode is bit-identical with and without the bonus. The shadow is rebuilt when the
env's terrain changes (a reset to a new terrain): it is cached under ``(pad_chunk, terrain)``.
Box2D's joint and contact warm-start impulses (and which contacts exist) cannot be set from
Python, so a shadow rollout follows the real env's continuation under the same actions and
dispersion closely, not bit for bit. Measured (``python -m study_server.lander.empowerment_report``,
metres, 464 rollouts of random, falling and landing play): in flight identical in most cases,
p90 1e-6, max 7e-6; with a leg on the ground median 4e-7, p90 2e-5, max 5e-3; ending in a crash
or off screen (both stop there) median 0, max 9e-3. In contact the physics itself depends that
much on the hidden solver state, which no observation determines. A bonus therefore depends in
its last digits on the shadow's earlier rollouts: the same calls in the same order reproduce it
exactly.

## Speed: a lean loop
Per call all random numbers (actions and both engine dispersions for N x T steps) are drawn in
one numpy call; per rollout the shadow is restored, then per step only ``apply_engines`` (shared
with the env, so engines act identically) and ``world.Step`` run: no observation arrays, reward
or info; the off-screen test is skipped when the lander is too far from both edges to reach one
within T steps. A crash is found by polling the lander's contacts after each step (Box2D's
``touching``, what the env's listener reacts to); the shadow has no contact listener, whose
Python callbacks cost a fifth of a bonus in contact states. ``study-server bench --sections
sim`` measures all of it beside the naive approach.

## Velocity iterations: fewer only where they change nothing
Box2D's ``world.Step`` with the stock 180 velocity iterations is most of the cost: in flight one
step takes about nine times as long as with 10 iterations. They solve the two leg joints and any
ground contacts. From a *settled* state (``is_settled``: both legs resting at their joint limits,
turning less than 1e-3 rad/s against the lander, and no point of any body able to reach the terrain
within T steps even at its speed plus 20 m/s) there are only the two resting joints, already
warm-started, and ``EmpowermentConfig.settled_velocity_iterations`` (default 10) iterations are
used; every other state gets the stock 180. Measured on 1293 settled states of 20 random-play
episodes, random rollouts: 3 to 60 iterations all land within 1.9e-6 m of 180, which is also how
far two runs of 180 iterations land apart (the warm-start state a previous rollout leaves behind);
2 iterations within 3.8e-6 m, 1 iteration 1e-3 m. In states that are not settled, fewer iterations
do matter: while the legs swing out after a reset, 30 iterations move a rollout by up to 2.4e-4 m,
and with a leg on the ground 10 iterations change ``trace`` by 160 % (median). About two thirds of
the states of random play are settled; ``tests/test_empowerment.py`` checks the 1e-5 m agreement
and that the clearance test is conservative. ``settled_velocity_iterations=180`` gives the stock
physics everywhere (the study copilots shipped before this option were trained that way).

## Terminal states inside a rollout
A rollout stops early where the real episode would end physically: when the lander body touches
the ground (``game_over``, a crash) or the lander leaves the screen (``|x| >= 1``). Its final
position is the one where it stopped (a crashed lander's further tumbling, or a lander flying on
off-screen, is no state the game can be in). Success, sleep and timeout do not stop a rollout:
success needs the env's landed-step counter (not in a snapshot) and a landed lander barely moves
within T steps; a lander cannot fall asleep within T steps of a rollout (Box2D waits 0.5 s), and a
timeout is not physical. A rollout from a state that is already over (``game_over`` or off
screen) takes no step at all.

## Naive approach (``lander/naive_bonus.py``), for the benchmark only
The original code rolled out on the live env through gymnasium's ``step`` and restored it in
place (``naive_bonus(step="gymnasium")``; ``step="env"`` uses our leaner env step instead). That
is FLAWED: it draws the game's RNG, and in-place restore cannot reset Box2D's hidden contact and
warm-start state, so every bonus perturbs the real game. It is kept only to measure the speed-up.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from study_server.lander.env import (
    LEG_DOWN,
    N_ACTIONS,
    PAD_Y,
    POSITION_ITERATIONS,
    SCALE,
    TIME_STEP,
    VELOCITY_ITERATIONS,
    AveLunarLander,
    H,
    Snapshot,
    W,
    apply_engines,
)

ESTIMATORS = ("pooled", "trace")
# Final positions in observation units, with the formulas of AveLunarLander._observe.
_X0, _X_HALF = W / 2, W / 2
_Y0, _Y_HALF = PAD_Y + LEG_DOWN / SCALE, H / 2
# A lander cannot change its speed by this much within a rollout (the engines add at most about
# 0.5 m/s per step, contacts do not speed it up), so one farther than T steps at (speed + this)
# from both edges cannot leave the screen, and the rollouts skip the per-step off-screen test.
_SPEED_MARGIN = 20.0  # m/s

# Legs rest in flight where their joint motors hold them, at a joint limit (the env's lower 0.4
# for legs[0], upper -0.4 for legs[1]); as relative angles (leg minus lander) those are offset by
# the -/+0.05 rad each leg was built turned by. Settled legs sit 0.002-0.006 rad inside the limit.
_LEG_REST = (0.4 - 0.05, -0.4 + 0.05)  # rad
_LEG_REST_TOLERANCE = 0.01  # rad
_LEG_SETTLED_SPIN = 1e-3  # rad/s relative to the lander
_BODY_REACH = 1.0  # m: no point of the lander's or a leg's polygon lies farther from its origin

TerrainSource = AveLunarLander | tuple[int, Sequence[tuple[float, float]]]
"""An env (its current terrain) or a recorded ``(pad_chunk, terrain)`` pair."""


@dataclass(frozen=True)
class EmpowermentConfig:
    """How the empowerment bonus is computed (record it with every run that uses one)."""

    n_rollouts: int = 10
    """N: random-action rollouts from the current state (paper: 10)."""
    horizon: int = 5
    """T: steps per rollout (paper: 5)."""
    estimator: Literal["pooled", "trace"] = "pooled"
    """pooled: variance of the flattened N x 2 final (x, y), paper-literal; trace: var_x + var_y,
    about 1e4 times smaller (see the module docstring), so it needs its own c_emp."""
    settled_velocity_iterations: int = 10
    """Box2D velocity iterations of the rollouts from a *settled* state: both legs resting at
    their joint limits and no body able to reach the ground within T steps (the stock 180
    everywhere else). From such states 3 or more reproduce the stock positions to 2e-6 m, the
    scatter of the rollouts themselves (module docstring). 180 = the stock physics everywhere."""

    def __post_init__(self) -> None:
        if self.n_rollouts < 2:
            raise ValueError(f"n_rollouts must be >= 2 for a variance, got {self.n_rollouts}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {self.estimator!r}")
        if self.settled_velocity_iterations < 1:
            raise ValueError(
                f"settled_velocity_iterations must be >= 1, got {self.settled_velocity_iterations}"
            )


def estimate(positions: np.ndarray | Sequence[Sequence[float]], estimator: str) -> float:
    """The bonus from N x 2 final (x, y): ``pooled`` or ``trace`` (see the module docstring).

    ``pooled`` is ``np.var(positions)``, ``trace`` is ``np.var(positions, axis=0).sum()``
    (population variances), computed in plain Python: for 20 numbers that is several times
    faster than numpy's reductions and agrees with them to rounding.
    """
    rows = positions.tolist() if isinstance(positions, np.ndarray) else positions
    xs = [float(r[0]) for r in rows]
    ys = [float(r[1]) for r in rows]
    if estimator == "pooled":
        return _variance(xs + ys)
    if estimator == "trace":
        return _variance(xs) + _variance(ys)
    raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")


def _variance(values: list[float]) -> float:
    mean = sum(values) / len(values)
    return sum([(v - mean) * (v - mean) for v in values]) / len(values)


def terrain_key(source: TerrainSource) -> tuple[int, tuple[tuple[float, float], ...]]:
    """The ``(pad_chunk, terrain)`` pair a shadow env is built from, of an env or a pair."""
    if isinstance(source, AveLunarLander):
        if source.lander is None:
            raise RuntimeError("the env has no world yet: call reset() first")
        return source.pad_chunk, tuple(source.terrain)
    pad_chunk, terrain = source
    return int(pad_chunk), tuple((float(x), float(y)) for x, y in terrain)


class EmpowermentBonus:
    """The bonus at an env's current state, from shadow rollouts; the env is left bit-identical.

    ``seed`` seeds this object's own numpy Generator, the only source of the rollouts' actions
    and engine dispersion. Calls on the same states in the same order give the same values.
    """

    def __init__(self, config: EmpowermentConfig, seed: int):
        self.config = config
        self.rng = np.random.default_rng(seed)
        self._shadow: AveLunarLander | None = None
        self._shadow_key: tuple | None = None

    def start_episode(self, env: AveLunarLander) -> None:
        """Nothing to set up: shadow rollouts read the env only when called (the in-place
        bonus of ``lander.in_place`` hooks into the env's step here)."""

    def __call__(self, env: AveLunarLander) -> float:
        """The bonus at ``env``'s current state (``env`` is only read)."""
        return self.from_snapshot(env, env.snapshot())

    def from_snapshot(self, terrain_source: TerrainSource, snap: Snapshot) -> float:
        """The bonus at a recorded state: ``snap`` on the terrain of ``terrain_source``.

        ``terrain_source`` is an env (its current terrain) or a ``(pad_chunk, terrain)`` pair as
        the env's ``pad_chunk`` / ``terrain`` give them: for computing bonuses later, off the game
        loop, from recorded snapshots. ``self(env)`` is ``self.from_snapshot(env,
        env.snapshot())``.
        """
        return estimate(self._final(terrain_source, snap), self.config.estimator)

    def final_positions(
        self, terrain_source: TerrainSource, snap: Snapshot | None = None
    ) -> np.ndarray:
        """The N x 2 final (x, y), in observation units, of N fresh rollouts from an env's
        current state, or from a recorded ``snap`` on ``terrain_source``'s terrain.

        Draws this object's RNG exactly as a bonus call does: ``estimate(final_positions(env),
        estimator)`` is the bonus that the same call of ``self(env)`` would have returned.
        """
        if snap is None:
            if not isinstance(terrain_source, AveLunarLander):
                raise TypeError("a recorded terrain needs the snapshot to roll out from")
            snap = terrain_source.snapshot()
        return np.array(self._final(terrain_source, snap))

    def shadow_for(self, terrain_source: TerrainSource) -> AveLunarLander:
        """The shadow env for ``terrain_source``'s terrain, rebuilt when the terrain changed."""
        key = terrain_key(terrain_source)
        if self._shadow is None or key != self._shadow_key:
            pad_chunk, terrain = key
            self._shadow = AveLunarLander.from_terrain(pad_chunk, terrain)
            # The rollouts poll the lander's contacts instead: the listener's Python callbacks
            # cost a fifth of a bonus in contact states.
            self._shadow.world.contactListener = None
            self._shadow_key = key
        return self._shadow

    @property
    def shadow(self) -> AveLunarLander | None:
        """The current shadow env (None before the first call)."""
        return self._shadow

    def _final(self, terrain_source: TerrainSource, snap: Snapshot) -> list[tuple[float, float]]:
        shadow = self.shadow_for(terrain_source)
        n, horizon = self.config.n_rollouts, self.config.horizon
        # One draw for the whole call: an action and the two dispersion numbers per step.
        u = self.rng.random((n, horizon, 3))
        actions = (u[:, :, 0] * N_ACTIONS).astype(np.int64)
        dispersion = (-1.0 + 2.0 * u[:, :, 1:]) / SCALE  # as the env: uniform(-1, 1) / SCALE
        settled = is_settled(snap, shadow.terrain, horizon)
        v_iters = self.config.settled_velocity_iterations if settled else VELOCITY_ITERATIONS
        return _rollouts(
            shadow, snap, actions.tolist(), dispersion.tolist(), v_iters, poll=not settled
        )


def is_settled(snap: Snapshot, terrain: Sequence[tuple[float, float]], horizon: int) -> bool:
    """Whether rollouts of ``horizon`` steps from ``snap`` may use fewer velocity iterations.

    True when both legs rest at their joint limits (within 0.01 rad, turning less than 1e-3 rad/s
    against the lander) and no point of any body can reach the terrain within ``horizon`` steps,
    even at its current speed plus ``_SPEED_MARGIN``: then the solver has only the two resting
    joints to solve and no contact can begin (module docstring, "Velocity iterations").
    """
    lander = snap.lander
    if snap.game_over or any(snap.leg_contacts):
        return False
    for leg, rest in zip(snap.legs, _LEG_REST, strict=True):
        if abs(leg.angle - lander.angle - rest) > _LEG_REST_TOLERANCE:
            return False
        if abs(leg.angular_velocity - lander.angular_velocity) > _LEG_SETTLED_SPIN:
            return False
    bodies = (lander, *snap.legs)
    speed = max(math.hypot(*b.linear_velocity) for b in bodies)
    speed += abs(lander.angular_velocity) * _BODY_REACH + _SPEED_MARGIN
    reach = horizon * TIME_STEP * speed + _BODY_REACH
    x_lo = min(b.position[0] for b in bodies) - reach
    x_hi = max(b.position[0] for b in bodies) + reach
    top = 0.0  # the world's bottom edge
    for (x1, y1), (x2, y2) in zip(terrain[:-1], terrain[1:], strict=True):
        if x2 >= x_lo and x1 <= x_hi:
            top = max(top, y1, y2)
    return min(b.position[1] for b in bodies) - reach > top


def rollout_final_positions(
    shadow: AveLunarLander,
    snap: Snapshot,
    actions: np.ndarray,
    dispersion: np.ndarray,
    velocity_iterations: int = VELOCITY_ITERATIONS,
) -> np.ndarray:
    """Final (x, y) in observation units of rollouts on ``shadow`` from ``snap``: the lean loop.

    ``actions`` is N x T (ints in 0..5), ``dispersion`` N x T x 2 (the env's two dispersion
    numbers per step, uniform in [-1/SCALE, 1/SCALE]). Row i starts from ``snap`` and takes
    ``actions[i]``; it stops early at a crash or off screen (see the module docstring). Box2D
    steps with ``velocity_iterations`` (the stock 180 unless given).
    """
    actions_l, dispersion_l = np.asarray(actions).tolist(), np.asarray(dispersion).tolist()
    return np.array(_rollouts(shadow, snap, actions_l, dispersion_l, velocity_iterations))


def _rollouts(
    shadow: AveLunarLander,
    snap: Snapshot,
    actions: list[list[int]],
    dispersion: list[list[list[float]]],
    v_iters: int,
    poll: bool = True,
) -> list[tuple[float, float]]:
    # Python lists and floats throughout: numpy scalars in this loop would cost more than the
    # bookkeeping of the physics itself. ``poll``: test for a crash after each step (not needed
    # when no contact can begin, see is_settled).
    lander, restore, step = shadow.lander, shadow.restore, shadow.world.Step
    dt, p_iters = TIME_STEP, POSITION_ITERATIONS
    (x, _), (vx, vy) = snap.lander.position, snap.lander.linear_velocity
    reach = len(actions[0]) * dt * (math.hypot(vx, vy) + _SPEED_MARGIN)
    check_edges = not reach < x < W - reach
    out = []
    for acts, disps in zip(actions, dispersion, strict=True):
        restore(snap)
        crashed = snap.game_over
        for a, (d0, d1) in zip(acts, disps, strict=True):
            # Checked before each step, so a state that is already over takes no step at all.
            # Off screen is the env's |obs x| >= 1, i.e. x <= 0 or x >= W.
            if crashed or (check_edges and not 0.0 < lander.position.x < W):
                break
            apply_engines(lander, a, d0, d1)
            step(dt, v_iters, p_iters)
            if poll:
                # The env's crash: the lander body touches the ground (its fixture collides
                # with nothing else). ``touching`` is what Box2D's BeginContact reports.
                crashed = any(edge.contact.touching for edge in lander.contacts)
        p = lander.position
        out.append(((p.x - _X0) / _X_HALF, (p.y - _Y0) / _Y_HALF))
    return out
