"""The six discrete actions as the stock continuous env's engine commands, and their impulses.

Action ``a`` fires the main engine when ``a >= 3`` and the side engine ``a % 3`` (0 left, 1 none,
2 right), each at ``THROTTLE``; ``NOOP`` (1) fires nothing. ``apply_engines`` is shared by the
env (``env.py``, whose docstring is the game's spec) and the lean empowerment rollouts, so that
both move the lander identically.
"""

from __future__ import annotations

import math
from typing import Any

from gymnasium.envs.box2d.lunar_lander import (
    MAIN_ENGINE_POWER,
    MAIN_ENGINE_Y_LOCATION,
    SCALE,
    SIDE_ENGINE_AWAY,
    SIDE_ENGINE_HEIGHT,
    SIDE_ENGINE_POWER,
)

THROTTLE = 0.75  # the discrete actions' engine command magnitude
MAIN_POWER = (THROTTLE + 1.0) * 0.5  # 0.875: stock continuous mapping of main = +0.75
SIDE_POWER = THROTTLE  # 0.75
N_ACTIONS = 6
NOOP = 1


def action_to_engines(action: int) -> tuple[float, float]:
    """(main, side) continuous engine commands of a discrete action."""
    main = THROTTLE if action >= 3 else -THROTTLE
    side = (-THROTTLE, 0.0, THROTTLE)[action % 3]
    return main, side


def apply_engines(lander: Any, action: int, d0: float, d1: float) -> tuple[float, float]:
    """Apply the impulses of a discrete action to ``lander``, as the stock continuous env does.

    ``d0, d1`` are the two dispersion numbers, uniform in [-1/SCALE, 1/SCALE]. Returns the
    (main, side) powers for the fuel cost. Shared by the env and the lean empowerment rollouts so
    that both move the lander identically.
    """
    if action == NOOP:  # nothing fires: skip reading the body (rollouts take this path often)
        return 0.0, 0.0
    angle = lander.angle
    tip0, tip1 = math.sin(angle), math.cos(angle)
    side0, side1 = -tip1, tip0
    p = lander.position
    px, py = p.x, p.y  # unpacking the b2Vec2 itself costs twice as much
    m_power = 0.0
    if action >= 3:
        m_power = MAIN_POWER
        k = MAIN_ENGINE_Y_LOCATION / SCALE + 2 * d0
        ox = tip0 * k + side0 * d1
        oy = -tip1 * k - side1 * d1
        f = MAIN_ENGINE_POWER * m_power
        lander.ApplyLinearImpulse((-ox * f, -oy * f), (px + ox, py + oy), True)
    s_power = 0.0
    r = action % 3
    if r != 1:
        direction = -1.0 if r == 0 else 1.0
        s_power = SIDE_POWER
        k = 3 * d1 + direction * SIDE_ENGINE_AWAY / SCALE
        ox = tip0 * d0 + side0 * k
        oy = -tip1 * d0 - side1 * k
        f = SIDE_ENGINE_POWER * s_power
        pos = (px + ox - tip0 * 17 / SCALE, py + oy + tip1 * SIDE_ENGINE_HEIGHT / SCALE)
        lander.ApplyLinearImpulse((-ox * f, -oy * f), pos, True)
    return m_power, s_power
