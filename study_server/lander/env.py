"""AvE Lunar Lander: the stock gymnasium LunarLander physics with a landing pad that moves.

This is the task of the AvE user study (Du et al. 2020, after Reddy et al. 2018). The physics,
bodies and constants are gymnasium 1.4's ``LunarLander``; what differs is listed here, and this
docstring is the spec that ``tests/test_lander_env.py`` checks rule by rule.

## Terrain and pad
The terrain has ``CHUNKS = 11`` chunks over ``W = 20 m`` (``chunk_x[i] = 2 m * i``). Each reset
draws the pad chunk ``c`` uniformly from ``1..9`` **from the env's seeded RNG**; the pad spans
``chunk_x[c-1] .. chunk_x[c+1]`` (4 m wide, centred at ``2c m``), and the terrain heights
``c-2 .. c+2`` are flattened to ``H / 4``. The flags stand at the pad's two ends.

## Action space: ``Discrete(6)``
Each action maps onto the continuous engines at throttle ``THROTTLE = 0.75``:

| action | main engine          | side engine                             |
|--------|----------------------|-----------------------------------------|
| 0      | off                  | pushes left, turns counter-clockwise    |
| 1      | off                  | off (noop)                              |
| 2      | off                  | pushes right, turns clockwise           |
| 3      | on (power 0.875)     | pushes left, turns counter-clockwise    |
| 4      | on (power 0.875)     | off                                     |
| 5      | on (power 0.875)     | pushes right, turns clockwise           |

``main = +0.75 if a >= 3 else -0.75``; ``side = (-0.75, 0, +0.75)[a % 3]``. With the stock
continuous mapping the main engine then fires at power ``(0.75 + 1) / 2 = 0.875`` and a side engine
at ``0.75``. So the human's Left key (push left) is side -0.75 and Right is side +0.75.

## Observation space: ``Box(9,)``
| index | meaning                                                            |
|-------|--------------------------------------------------------------------|
| 0     | x relative to the screen centre, ``(x - W/2) / (W/2)``              |
| 1     | y relative to the pad height, ``(y - (H/4 + LEG_DOWN/SCALE)) / (H/2)`` |
| 2, 3  | linear velocity, stock normalisation                                |
| 4     | angle (rad)                                                          |
| 5     | angular velocity, stock normalisation (``20 * omega / FPS``)         |
| 6, 7  | left / right leg ground contact (0 or 1)                             |
| 8     | pad centre x normalised like index 0: ``(2c - 10) / 10``             |

The copilot never sees index 8 (it is masked to 0, see ``study_server.copilot.observation``).

## Rewards
Shaping potential ``phi = -100 |v| - 100 |angle| + 10 leg_l + 10 leg_r`` where ``|v|`` is the
norm of observation 2..3; in ``solo`` mode (a pilot that may know the pad) ``phi`` also has
``-100 * dist(lander, pad)`` with the distance in observation units,
``sqrt((o0 - o8)^2 + o1^2)``. Step reward ``r_t = phi_t - phi_{t-1} - fuel`` with
``fuel = 0.3 * main_power + 0.03 * side_power``. At episode end the **terminal reward replaces
the step reward**: +100 for success, -100 for crash, off_screen and timeout; a lander asleep off
the pad keeps its shaped step reward.

## Episode end and ``info["outcome"]``
Checked after each physics step, in this order:
- ``crash``: the lander body (not a leg) touched the ground.
- ``off_screen``: ``|o0| >= 1``.
- ``success``: both legs in ground contact with the lander's centre x between the flags, for more
  than ``SUCCESS_STEPS = 3`` consecutive steps (so a lander at rest on the pad succeeds on its 4th
  step). This is the original code's test (yuqingd/ave
  ``empowerment_lander/envs/lunar_lander_emp.py:385-393``); Reddy et al.'s tested the centre x
  alone, at the episode's end.
- ``asleep_off_pad``: Box2D put the lander to sleep (at rest) without a success.
- ``timeout``: ``max_steps`` steps taken (1000 in simulation, 500 in the human study); this is a
  truncation in gymnasium's terms, every other outcome a termination.
``info["outcome"]`` is ``None`` while the episode runs. ``info`` also has ``pad_chunk``,
``steps``, ``main_power`` / ``side_power`` of the step, and ``landed``: the success rule on the
leg contacts that this step's physics made, read before ``before_outcome`` runs (so equal to
``outcome == "success"`` unless an original-mode bonus changed the flags the outcome reads).

``before_outcome`` (default None): a function of the env called inside ``step`` after the
physics, observation and shaping and before the outcome test. Only the original code's in-place
empowerment rollouts use it (``study_server.lander.in_place``, issue 14), as the original
computed its bonus at that point of its step.

## Arguments
``AveLunarLander(solo=False, max_steps=1000)``: ``solo`` adds the pad-distance term to the
shaping (the full pilot trains with it; copilots train without it).

## State transfer and shadow copies (for the empowerment rollouts)
``snapshot()`` reads the dynamic state (pose, velocities and awake flag of the lander and both
legs, the leg contact flags, ``game_over``); ``restore(snap)`` sets it on *another* env.
``shadow()`` returns a second env with this env's terrain and pad (``from_terrain(pad_chunk,
terrain)`` builds one from recorded terrain): rollouts run on it, so the game's world and RNG are
never touched. ``restore`` cannot set Box2D's hidden joint and contact warm-start impulses, so a
shadow continues a snapshot closely (see ``tests/test_empowerment.py``), not bit for bit.

## Registered id
``study_server/AveLunarLander-v0`` (``gymnasium.make("study_server/AveLunarLander-v0")``).

## Version history
- v0: this spec. Differences from the original AvE code: the pad chunk is drawn from the seeded
  RNG (the original used the unseeded global numpy RNG), timeout is an outcome of its own (the
  original lumped it with crash).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import Box2D
import gymnasium as gym
import numpy as np
from Box2D.b2 import edgeShape, fixtureDef, polygonShape, revoluteJointDef
from gymnasium import spaces
from gymnasium.envs.box2d.lunar_lander import (
    FPS,
    INITIAL_RANDOM,
    LANDER_POLY,
    LEG_AWAY,
    LEG_DOWN,
    LEG_H,
    LEG_SPRING_TORQUE,
    LEG_W,
    SCALE,
    VIEWPORT_H,
    VIEWPORT_W,
    ContactDetector,
)
from gymnasium.utils import seeding

from study_server.lander.engines import MAIN_POWER as MAIN_POWER
from study_server.lander.engines import N_ACTIONS, NOOP, apply_engines
from study_server.lander.engines import SIDE_POWER as SIDE_POWER
from study_server.lander.engines import THROTTLE as THROTTLE
from study_server.lander.engines import action_to_engines as action_to_engines
from study_server.lander.snapshot import Snapshot, body_state, set_body_state

ENV_ID = "study_server/AveLunarLander-v0"

W = VIEWPORT_W / SCALE  # 20 m: world width
H = VIEWPORT_H / SCALE  # 13.33 m: world height
CHUNKS = 11
CHUNK_X = [W / (CHUNKS - 1) * i for i in range(CHUNKS)]  # m
PAD_Y = H / 4  # m: height of the flattened pad
PAD_CHUNKS = range(1, 10)  # the pad centre chunk c is drawn uniformly from these
TIME_STEP = 1.0 / FPS  # s: one physics step; these three are the stock env's world.Step arguments
VELOCITY_ITERATIONS = 6 * 30
POSITION_ITERATIONS = 2 * 30
SUCCESS_STEPS = 3  # success needs more than this many consecutive steps landed in the flags
OBS_DIM = 9
PAD_OBS_INDEX = 8
TERMINAL_REWARD = 100.0
OUTCOMES = ("success", "crash", "off_screen", "timeout", "asleep_off_pad")


def pad_center_obs(chunk: int) -> float:
    """Observation index 8 for pad chunk ``chunk``: the pad centre x normalised like x."""
    return (CHUNK_X[chunk] - W / 2) / (W / 2)


class AveLunarLander(gym.Env):
    """The AvE Lunar Lander task; see the module docstring for the full spec."""

    metadata = {"render_modes": [], "render_fps": FPS}

    def __init__(self, solo: bool = False, max_steps: int = 1000):
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.solo = solo
        self.max_steps = max_steps
        self.action_space = spaces.Discrete(N_ACTIONS)
        low = np.array([-2.5, -2.5, -10, -10, -2 * math.pi, -10, 0, 0, -1], dtype=np.float32)
        high = np.array([2.5, 2.5, 10, 10, 2 * math.pi, 10, 1, 1, 1], dtype=np.float32)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.world: Any = None
        self.lander: Any = None
        self.legs: list[Any] = []
        self.game_over = False
        self.pad_chunk = 5
        self.terrain: list[tuple[float, float]] = []
        self.steps = 0
        self._landed_steps = 0
        self._physics_landed_steps = 0
        self._prev_shaping: float | None = None
        # ORIGINAL MODE only (study_server.lander.in_place): called in ``step`` after the
        # physics, the observation and the shaping, before the outcome test, as the original
        # computed its bonus inside its step. None (always, in the clean modes): nothing runs.
        self.before_outcome: Callable[[AveLunarLander], None] | None = None

    # ---- geometry the renderer and rollouts read ----
    @property
    def helipad_x1(self) -> float:
        return CHUNK_X[self.pad_chunk - 1]

    @property
    def helipad_x2(self) -> float:
        return CHUNK_X[self.pad_chunk + 1]

    def render_state(self) -> dict[str, Any]:
        """Poses for drawing: world metres, angles in radians."""
        return {
            "lander": (*self.lander.position, self.lander.angle),
            "legs": [(*leg.position, leg.angle) for leg in self.legs],
        }

    @classmethod
    def from_terrain(
        cls,
        pad_chunk: int,
        terrain: Sequence[tuple[float, float]],
        *,
        solo: bool = False,
        max_steps: int = 1000,
        seed: int | None = None,
    ) -> AveLunarLander:
        """An env on a given (e.g. recorded) terrain and pad, lander and legs at their start pose.

        The world is built exactly as ``reset`` builds it, but no RNG is drawn: the lander gets no
        initial push and no engine-off first step is taken. Meant for ``restore()`` (shadow
        rollouts, constructed test states); ``step()`` works too, ``seed`` seeding its engine
        dispersion.
        """
        if pad_chunk not in PAD_CHUNKS:
            raise ValueError(f"pad_chunk must be in 1..9, got {pad_chunk}")
        if len(terrain) != CHUNKS:
            raise ValueError(f"terrain must have {CHUNKS} points, got {len(terrain)}")
        env = cls(solo=solo, max_steps=max_steps)
        if seed is not None:
            env.np_random = seeding.np_random(seed)[0]
        env._create_world(pad_chunk, [(float(x), float(y)) for x, y in terrain], None)
        env._prev_shaping = env._shaping(env._observe())
        return env

    def shadow(self) -> AveLunarLander:
        """A second env with this env's terrain and pad: rollouts on it never touch the game."""
        if self.lander is None:
            raise RuntimeError("call reset() before shadow()")
        return type(self).from_terrain(
            self.pad_chunk, self.terrain, solo=self.solo, max_steps=self.max_steps
        )

    # ---- gymnasium API ----
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._build_world(self.np_random)
        self.steps = 0
        self._landed_steps = 0
        self._physics_landed_steps = 0
        self._prev_shaping = None
        # As the stock env does, one engine-off physics step makes the first observation; it is
        # not counted as a step of the episode.
        obs, _, _ = self._physics_step(NOOP)
        self._prev_shaping = self._shaping(obs)
        return obs, {"pad_chunk": self.pad_chunk, "outcome": None, "steps": 0}

    def step(self, action):
        if self.lander is None:
            raise RuntimeError("call reset() before step()")
        action = int(action)
        if not 0 <= action < N_ACTIONS:
            raise ValueError(f"action must be in 0..{N_ACTIONS - 1}, got {action}")
        obs, m_power, s_power = self._physics_step(action)
        self.steps += 1
        shaping = self._shaping(obs)
        reward = shaping - self._prev_shaping - 0.3 * m_power - 0.03 * s_power
        self._prev_shaping = shaping
        landed = self._count_physics_landing(obs)
        if self.before_outcome is not None:
            self.before_outcome(self)
        outcome = self._outcome(obs)
        if outcome == "success":
            reward = TERMINAL_REWARD
        elif outcome in ("crash", "off_screen", "timeout"):
            reward = -TERMINAL_REWARD
        terminated = outcome is not None and outcome != "timeout"
        truncated = outcome == "timeout"
        info = {
            "outcome": outcome,
            "pad_chunk": self.pad_chunk,
            "steps": self.steps,
            "main_power": m_power,
            "side_power": s_power,
            "landed": landed,
        }
        return obs, float(reward), terminated, truncated, info

    # ---- internals ----
    def _build_world(self, rng: np.random.Generator) -> None:
        """Create terrain, lander and legs; the same RNG state gives the same world."""
        pad_chunk = int(rng.integers(PAD_CHUNKS.start, PAD_CHUNKS.stop))
        height = rng.uniform(0, H / 2, size=(CHUNKS + 1,))
        c = pad_chunk
        for i in range(c - 2, c + 3):
            height[i] = PAD_Y  # c - 2 may be -1: the original flattens height[-1] then, as do we
        smooth_y = [0.33 * (height[i - 1] + height[i] + height[i + 1]) for i in range(CHUNKS)]
        terrain = [(CHUNK_X[i], smooth_y[i]) for i in range(CHUNKS)]
        push = (
            rng.uniform(-INITIAL_RANDOM, INITIAL_RANDOM),
            rng.uniform(-INITIAL_RANDOM, INITIAL_RANDOM),
        )
        self._create_world(pad_chunk, terrain, push)

    def _create_world(
        self, pad_chunk: int, terrain: list[tuple[float, float]], push: tuple[float, float] | None
    ) -> None:
        """Build the Box2D world on ``terrain``; ``push`` is the lander's initial random force.

        ``reset`` and ``from_terrain`` (shadow copies) share this, so both build the same bodies,
        fixtures and joints in the same order.
        """
        self.world = Box2D.b2World(gravity=(0, -10.0))
        # ContactDetector only reads .lander, .legs and writes .game_over / ground_contact.
        self.world.contactListener_keepref = ContactDetector(self)
        self.world.contactListener = self.world.contactListener_keepref
        self.game_over = False
        self.pad_chunk = pad_chunk
        self.terrain = terrain
        moon = self.world.CreateStaticBody(shapes=edgeShape(vertices=[(0, 0), (W, 0)]))
        for p1, p2 in zip(self.terrain[:-1], self.terrain[1:], strict=True):
            moon.CreateEdgeFixture(vertices=[p1, p2], density=0, friction=0.1)

        initial_x, initial_y = W / 2, H
        self.lander = self.world.CreateDynamicBody(
            position=(initial_x, initial_y),
            angle=0.0,
            fixtures=fixtureDef(
                shape=polygonShape(vertices=[(x / SCALE, y / SCALE) for x, y in LANDER_POLY]),
                density=5.0,
                friction=0.1,
                categoryBits=0x0010,
                maskBits=0x001,
                restitution=0.0,
            ),
        )
        if push is not None:
            self.lander.ApplyForceToCenter(push, True)
        self.legs = []
        for i in (-1, +1):
            leg = self.world.CreateDynamicBody(
                position=(initial_x - i * LEG_AWAY / SCALE, initial_y),
                angle=i * 0.05,
                fixtures=fixtureDef(
                    shape=polygonShape(box=(LEG_W / SCALE, LEG_H / SCALE)),
                    density=1.0,
                    restitution=0.0,
                    categoryBits=0x0020,
                    maskBits=0x001,
                ),
            )
            leg.ground_contact = False
            rjd = revoluteJointDef(
                bodyA=self.lander,
                bodyB=leg,
                localAnchorA=(0, 0),
                localAnchorB=(i * LEG_AWAY / SCALE, LEG_DOWN / SCALE),
                enableMotor=True,
                enableLimit=True,
                maxMotorTorque=LEG_SPRING_TORQUE,
                motorSpeed=+0.3 * i,
            )
            if i == -1:
                rjd.lowerAngle, rjd.upperAngle = 0.9 - 0.5, 0.9
            else:
                rjd.lowerAngle, rjd.upperAngle = -0.9, -0.9 + 0.5
            leg.joint = self.world.CreateJoint(rjd)
            self.legs.append(leg)

    def _physics_step(self, action: int) -> tuple[np.ndarray, float, float]:
        """Fire the engines of ``action`` (with the env RNG's dispersion) and step Box2D once."""
        dispersion = self.np_random.uniform(-1.0, 1.0, size=2) / SCALE
        m_power, s_power = apply_engines(self.lander, action, dispersion[0], dispersion[1])
        self.world.Step(TIME_STEP, VELOCITY_ITERATIONS, POSITION_ITERATIONS)
        return self._observe(), m_power, s_power

    def _observe(self) -> np.ndarray:
        pos, vel = self.lander.position, self.lander.linearVelocity
        return np.array(
            [
                (pos.x - W / 2) / (W / 2),
                (pos.y - (PAD_Y + LEG_DOWN / SCALE)) / (H / 2),
                vel.x * (W / 2) / FPS,
                vel.y * (H / 2) / FPS,
                self.lander.angle,
                20.0 * self.lander.angularVelocity / FPS,
                1.0 if self.legs[0].ground_contact else 0.0,
                1.0 if self.legs[1].ground_contact else 0.0,
                pad_center_obs(self.pad_chunk),
            ],
            dtype=np.float32,
        )

    def _shaping(self, obs: np.ndarray) -> float:
        o = obs.astype(np.float64)
        phi = -100 * math.hypot(o[2], o[3]) - 100 * abs(o[4]) + 10 * o[6] + 10 * o[7]
        if self.solo:
            phi -= 100 * math.hypot(o[0] - o[8], o[1])
        return phi

    def _count_physics_landing(self, obs: np.ndarray) -> bool:
        """The success rule on the contacts this step's own physics made (``info["landed"]``).

        Read before ``before_outcome`` runs, so an original-mode bonus that leaves the legs'
        contact flags as its rollouts set them cannot change it; without one it is ``outcome ==
        "success"`` at every step.
        """
        in_flags = self.helipad_x1 <= self.lander.position.x <= self.helipad_x2
        both_legs = self.legs[0].ground_contact and self.legs[1].ground_contact
        self._physics_landed_steps = self._physics_landed_steps + 1 if in_flags and both_legs else 0
        over = self.game_over or abs(obs[0]) >= 1.0
        return not over and self._physics_landed_steps > SUCCESS_STEPS

    def _outcome(self, obs: np.ndarray) -> str | None:
        if self.game_over:
            return "crash"
        if abs(obs[0]) >= 1.0:
            return "off_screen"
        in_flags = self.helipad_x1 <= self.lander.position.x <= self.helipad_x2
        both_legs = self.legs[0].ground_contact and self.legs[1].ground_contact
        self._landed_steps = self._landed_steps + 1 if (in_flags and both_legs) else 0
        if self._landed_steps > SUCCESS_STEPS:
            return "success"
        if not self.lander.awake:
            return "asleep_off_pad"
        if self.steps >= self.max_steps:
            return "timeout"
        return None

    # ---- state transfer, for exact empowerment rollouts on a shadow copy ----
    def snapshot(self) -> Snapshot:
        """The dynamic state of the game (what a rollout needs to continue from here)."""
        return Snapshot(
            lander=body_state(self.lander),
            legs=(body_state(self.legs[0]), body_state(self.legs[1])),
            leg_contacts=(bool(self.legs[0].ground_contact), bool(self.legs[1].ground_contact)),
            game_over=self.game_over,
        )

    def restore(self, snap: Snapshot) -> None:
        """Set the bodies of *this* world from ``snap`` (used on a shadow env, never the game)."""
        set_body_state(self.lander, snap.lander)
        for leg, s, contact in zip(self.legs, snap.legs, snap.leg_contacts, strict=True):
            set_body_state(leg, s)
            leg.ground_contact = contact
        self.game_over = snap.game_over
