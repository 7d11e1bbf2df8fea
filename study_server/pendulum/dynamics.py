"""A torque-limited pendulum: the non-linear system of the paper's Figure 2.

State ``(theta, omega)``: angle in rad from the hanging-down position (``theta = ±pi`` is upright),
angular velocity in rad/s. Dynamics ``theta'' = -(g / l) sin(theta) - b omega + u / (m l^2)`` with
torque ``u`` in N m, integrated by fourth-order Runge-Kutta at ``DT``. An action is one torque held
for a fixed time; an action sequence is applied open-loop. Energy
``E = m l^2 omega^2 / 2 + m g l (1 - cos theta)``; the separatrix ``E = 2 m g l`` separates swinging
(below) from rotating (above) motion and passes through the upright equilibrium.
"""

from __future__ import annotations

import numpy as np

GRAVITY = 9.81  # m / s^2
LENGTH = 1.0  # m
MASS = 1.0  # kg
DT = 0.02  # s, integration step
SEPARATRIX_ENERGY = 2 * MASS * GRAVITY * LENGTH  # J


def accel(theta: np.ndarray, omega: np.ndarray, torque: np.ndarray, damping: float) -> np.ndarray:
    """Angular acceleration in rad / s^2."""
    return -(GRAVITY / LENGTH) * np.sin(theta) - damping * omega + torque / (MASS * LENGTH**2)


def energy(theta: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Mechanical energy in J (zero hanging at rest)."""
    return 0.5 * MASS * LENGTH**2 * omega**2 + MASS * GRAVITY * LENGTH * (1 - np.cos(theta))


def wrap(theta: np.ndarray) -> np.ndarray:
    """Angle mapped to [-pi, pi)."""
    return (theta + np.pi) % (2 * np.pi) - np.pi


def rollout(
    theta0: np.ndarray,
    omega0: np.ndarray,
    torques: np.ndarray,
    hold: float,
    damping: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Final (theta, omega) of every action sequence from every start state.

    ``theta0``, ``omega0``: shape (S,); ``torques``: (A, n), one row per sequence of ``n`` torques,
    each held for ``hold`` seconds. Returns two (S, A) arrays; theta is not wrapped (it counts
    turns), so nearby final states stay nearby.
    """
    theta = np.repeat(np.asarray(theta0, float)[:, None], len(torques), axis=1)
    omega = np.repeat(np.asarray(omega0, float)[:, None], len(torques), axis=1)
    substeps = max(1, round(hold / DT))
    h = hold / substeps
    for k in range(torques.shape[1]):
        u = torques[None, :, k]
        for _ in range(substeps):
            k1t, k1w = omega, accel(theta, omega, u, damping)
            k2t, k2w = (
                omega + h / 2 * k1w,
                accel(theta + h / 2 * k1t, omega + h / 2 * k1w, u, damping),
            )
            k3t, k3w = (
                omega + h / 2 * k2w,
                accel(theta + h / 2 * k2t, omega + h / 2 * k2w, u, damping),
            )
            k4t, k4w = omega + h * k3w, accel(theta + h * k3t, omega + h * k3w, u, damping)
            theta = theta + h / 6 * (k1t + 2 * k2t + 2 * k3t + k4t)
            omega = omega + h / 6 * (k1w + 2 * k2w + 2 * k3w + k4w)
    return theta, omega


def all_sequences(levels: np.ndarray, n: int) -> np.ndarray:
    """Every sequence of ``n`` torques from ``levels``: shape (len(levels) ** n, n)."""
    grids = np.meshgrid(*[np.asarray(levels, float)] * n, indexing="ij")
    return np.stack([g.ravel() for g in grids], axis=1) if n else np.zeros((1, 0))
