"""Outlines of the lander's bodies and of the flags in world metres, for drawings made from data.

The live page draws with viser (``web/scene.py``); the rerun recording (``server/recorder.py``)
and the analysis figures (``analysis/figures.py``) draw from recorded poses with these outlines,
so all of them show the bodies Box2D simulates: the lander polygon and two leg boxes, each at
its own pose.

A *pose* is 9 numbers: the lander's (x, y, angle), then ``env.legs[0]``'s and ``env.legs[1]``'s
(x, y, angle), metres and radians (``game_loop.read_pose``). ``legs[0]`` is jointed on the
lander's +x side (its ground contact is observation index 6), ``legs[1]`` on the -x side.
"""

from __future__ import annotations

import numpy as np
from gymnasium.envs.box2d.lunar_lander import LANDER_POLY, LEG_H, LEG_W, SCALE

POSE_DIM = 9
# Closed outlines (first point repeated) in body coordinates, metres.
BODY = np.array([*LANDER_POLY, LANDER_POLY[0]], dtype=np.float64) / SCALE
_hw, _hh = LEG_W / SCALE, LEG_H / SCALE  # polygonShape(box=...) takes half extents
LEG_BOX = np.array([(-_hw, -_hh), (_hw, -_hh), (_hw, _hh), (-_hw, _hh), (-_hw, -_hh)])
# Flags as gymnasium draws them (pixels at SCALE): a 50 px pole and a pennant at its top.
FLAG_POLE_M = 50 / SCALE
PENNANT = np.array([(0, 50), (0, 40), (25, 45), (0, 50)], dtype=np.float64) / SCALE


def _place(shape: np.ndarray, x: np.ndarray, y: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``shape`` (k, 2) rotated by ``a`` and moved to (x, y), for n poses: (n, k, 2)."""
    c, s = np.cos(a)[:, None], np.sin(a)[:, None]
    px, py = shape[None, :, 0], shape[None, :, 1]
    return np.stack([x[:, None] + c * px - s * py, y[:, None] + s * px + c * py], axis=-1)


def body_outlines(poses: np.ndarray) -> np.ndarray:
    """Lander polygons (n, 7, 2) of poses (n, >= 3): lander x, y, angle first."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, np.shape(poses)[-1])
    return _place(BODY, p[:, 0], p[:, 1], p[:, 2])


def leg_outlines(poses: np.ndarray) -> np.ndarray:
    """Both legs' boxes (n, 2, 5, 2) of poses (n, 9)."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, POSE_DIM)
    return np.stack([_place(LEG_BOX, p[:, j], p[:, j + 1], p[:, j + 2]) for j in (3, 6)], axis=1)


def flag_strips(flag_x: tuple[float, float], pad_y: float) -> list[np.ndarray]:
    """Two poles and two pennants as polylines (m): [pole, pennant, pole, pennant]."""
    out = []
    for fx in flag_x:
        out.append(np.array([(fx, pad_y), (fx, pad_y + FLAG_POLE_M)]))
        out.append(PENNANT + np.array([fx, pad_y]))
    return out
