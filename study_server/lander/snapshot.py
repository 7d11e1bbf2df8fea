"""The dynamic state of a game, read from its Box2D bodies and set back: what an exact empowerment
rollout on a shadow copy of the game starts from (``AveLunarLander.snapshot`` / ``restore``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class BodyState:
    """Everything Box2D lets us read and set of one body."""

    position: tuple[float, float]
    angle: float
    linear_velocity: tuple[float, float]
    angular_velocity: float
    awake: bool


@dataclass(frozen=True)
class Snapshot:
    """The game state the empowerment rollouts start from (lander, legs, contacts)."""

    lander: BodyState
    legs: tuple[BodyState, BodyState]
    leg_contacts: tuple[bool, bool]
    game_over: bool


def body_state(body: Any) -> BodyState:
    p, v = body.position, body.linearVelocity
    return BodyState(
        (float(p[0]), float(p[1])), float(body.angle), (float(v[0]), float(v[1])),
        float(body.angularVelocity), bool(body.awake),
    )  # fmt: skip


def set_body_state(body: Any, s: BodyState) -> None:
    # One SetTransform for position and angle: setting .position then .angle ends in the same pose
    # but costs three times as much (rollouts restore three bodies ten times per game step).
    body.transform = (s.position, s.angle)
    body.linearVelocity = s.linear_velocity
    body.angularVelocity = s.angular_velocity
    body.awake = s.awake
