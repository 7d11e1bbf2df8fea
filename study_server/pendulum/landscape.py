"""`study-server pendulum`: the variance proxy beside true empowerment over the pendulum's states.

The paper (Figure 2) motivates its proxy by comparing it with the known empowerment landscape of
a non-linear pendulum over a long horizon: both peak at the upright position and are low for
states with energy below the separatrix. We compute both on a grid of start states
``(theta, omega)``; the actions are ``levels`` torques evenly spaced in ``[-torque, torque]``,
each held for ``hold`` seconds, ``n_actions`` of them in an open-loop sequence.

Empowerment
    The capacity (bits) of the channel from the ``levels ** n_actions`` action sequences to the
    final state observed with additive Gaussian noise (``noise_theta``, ``noise_omega``),
    discretised into bins of one noise width (angle wrapped on the circle; angular velocity in
    ``[-omega_range, omega_range]``, the tails in the edge bins), computed by Blahut-Arimoto to
    within ``tol`` bits. Bins no action reaches with probability 1e-8 are dropped.

Proxy (paper Algorithm 1)
    The variance of the final states of ``proxy_sequences`` random open-loop sequences (the same
    sequences from every start state, so the map is not speckled by sampling). Final states are
    ``(theta, omega)`` with theta unwrapped, so a swing to the left and one to the right differ by
    their angle, not by a wrap-around. Algorithm 1 flattens the samples and takes one variance,
    which adds the spread between the two coordinates' means (a property of where the pendulum
    is, not of how diverse its futures are); with ``proxy_centred`` (default) each coordinate is
    centred first, i.e. the mean of the two per-coordinate variances.

Check
    "Peaks at the upright": among states at rest the upright scores highest, and it is in the
    top 10% of the whole grid (the grid's maximum itself may lie on the separatrix band, states
    the free pendulum carries slowly past the upright; the check prints where). "Low below the
    separatrix": the mean over states below the separatrix energy is lower than the mean above,
    and the state hanging at rest is in the bottom 5%.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from scipy.special import ndtr

from study_server.paths import RESULTS
from study_server.pendulum.blahut_arimoto import blahut_arimoto
from study_server.pendulum.dynamics import (
    GRAVITY,
    LENGTH,
    SEPARATRIX_ENERGY,
    all_sequences,
    energy,
    rollout,
    wrap,
)


def bin_probs(mean: np.ndarray, edges: np.ndarray, sigma: float, period: float | None):
    """P(mean + N(0, sigma^2) falls in each bin): shape (*mean.shape, len(edges) - 1).

    With ``period`` the axis is a circle and the images one period away are added (sigma is
    assumed much smaller than the period).
    """
    m = np.asarray(mean)[..., None]
    shifts = (-period, 0.0, period) if period else (0.0,)
    p = 0.0
    for s in shifts:
        p = p + ndtr((edges[1:] + s - m) / sigma) - ndtr((edges[:-1] + s - m) / sigma)
    return p


@dataclass
class PendulumConfig:
    """Pendulum (paper Fig. 2): heat maps of the variance proxy and of true empowerment."""

    seed: int = 0
    """Seed of the proxy's random action sequences."""
    n_theta: int = 61
    """Grid points of the start angle over [-pi, pi] (0 = hanging down, +-pi = upright)."""
    n_omega: int = 61
    """Grid points of the start angular velocity over [-omega_max, omega_max]."""
    omega_max: float = 8.0
    """Largest start angular velocity in rad/s (the separatrix peaks at 2 sqrt(g/l) = 6.26)."""
    torque: float = 1.0
    """Largest torque in N m (about a tenth of m g l: the pendulum cannot be lifted directly)."""
    levels: int = 3
    """Torque levels evenly spaced in [-torque, torque]."""
    hold: float = 1.0
    """Seconds each action's torque is held."""
    n_actions: int = 4
    """Actions per sequence; horizon = n_actions * hold seconds (4 s, two natural periods)."""
    damping: float = 0.0
    """Viscous damping in 1/s (0: the energy is conserved without torque)."""
    noise_theta: float = 0.3
    """Standard deviation of the Gaussian noise on the final angle, rad; also the bin width."""
    noise_omega: float = 0.6
    """Standard deviation of the noise on the final angular velocity, rad/s; also the bin width."""
    omega_range: float = 20.0
    """Final angular velocities are binned over [-omega_range, omega_range] rad/s."""
    tol: float = 1e-2
    """Blahut-Arimoto stops when its capacity bounds are this close, in bits."""
    proxy_sequences: int = 100
    """Random action sequences per proxy estimate (the same ones at every start state)."""
    proxy_centred: bool = True
    """Centre each final-state coordinate before taking the variance (see module docstring)."""
    out_png: Path = RESULTS / "pendulum.png"
    """The two heat maps side by side."""
    out_md: Path = RESULTS / "pendulum.md"
    """The text check, the settings and the exact command."""

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.linspace(-np.pi, np.pi, self.n_theta),
            np.linspace(-self.omega_max, self.omega_max, self.n_omega),
        )

    def torque_levels(self) -> np.ndarray:
        return np.linspace(-self.torque, self.torque, self.levels)

    def proxy(self, theta0: np.ndarray, omega0: np.ndarray) -> np.ndarray:
        """Variance proxy at each start state (flat arrays)."""
        rng = np.random.default_rng(self.seed)
        torques = rng.choice(self.torque_levels(), size=(self.proxy_sequences, self.n_actions))
        theta, omega = rollout(theta0, omega0, torques, self.hold, self.damping)
        final = np.stack([theta, omega], axis=-1)  # (S, N, 2)
        if self.proxy_centred:
            final = final - final.mean(axis=1, keepdims=True)
        return final.reshape(len(final), -1).var(axis=1)

    def empowerment(self, theta0: np.ndarray, omega0: np.ndarray) -> tuple[np.ndarray, float]:
        """Empowerment in bits at each start state, and the widest Blahut-Arimoto bracket left."""
        seqs = all_sequences(self.torque_levels(), self.n_actions)
        theta, omega = rollout(theta0, omega0, seqs, self.hold, self.damping)
        n_t = int(np.ceil(2 * np.pi / self.noise_theta))
        n_w = int(np.ceil(2 * self.omega_range / self.noise_omega))
        edges_t = np.linspace(-np.pi, np.pi, n_t + 1)
        edges_w = np.linspace(-self.omega_range, self.omega_range, n_w + 1)
        edges_w[0], edges_w[-1] = -np.inf, np.inf
        bits, gap = np.empty(len(theta)), 0.0
        for s in range(len(theta)):
            p_t = bin_probs(wrap(theta[s]), edges_t, self.noise_theta, 2 * np.pi)
            p_w = bin_probs(omega[s], edges_w, self.noise_omega, None)
            p_t, p_w = p_t[:, p_t.max(0) > 1e-8], p_w[:, p_w.max(0) > 1e-8]
            channel = (p_t[:, :, None] * p_w[:, None, :]).reshape(len(seqs), -1)
            channel /= channel.sum(1, keepdims=True)
            cap = blahut_arimoto(channel, tol=self.tol)
            bits[s] = cap.bits
            gap = max(gap, float(cap.upper_bits - cap.bits))
        return bits, gap

    def landscapes(self) -> dict[str, np.ndarray]:
        th, om = self.grid()
        TH, OM = np.meshgrid(th, om, indexing="ij")
        emp, gap = self.empowerment(TH.ravel(), OM.ravel())
        return {
            "theta": th,
            "omega": om,
            "proxy": self.proxy(TH.ravel(), OM.ravel()).reshape(TH.shape),
            "empowerment": emp.reshape(TH.shape),
            "energy": energy(TH, OM),
            "gap": np.array(gap),
        }

    def run(self) -> None:
        t0 = time.process_time()
        land = self.landscapes()
        seconds = time.process_time() - t0
        checks = {k: check(land["theta"], land["omega"], land[k], land["energy"]) for k in NAMES}
        self.out_png.parent.mkdir(parents=True, exist_ok=True)
        plot(land, self, self.out_png)
        md = self.markdown(checks, float(land["gap"]), seconds)
        self.out_md.parent.mkdir(parents=True, exist_ok=True)
        self.out_md.write_text(md)
        print(md)
        print(f"wrote {self.out_png} and {self.out_md}", file=sys.stderr)

    def png_link(self) -> str:
        return os.path.relpath(self.out_png.resolve(), self.out_md.resolve().parent)

    def command(self) -> str:
        """The command line that reruns this configuration (defaults left out)."""
        args = [f"--seed {self.seed}"]
        for f in fields(self):
            k, v = f.name, getattr(self, f.name)
            if k != "seed" and v != f.default:
                flag = k.replace("_", "-")
                if isinstance(v, bool):
                    args.append(f"--{flag}" if v else f"--no-{flag}")
                else:
                    args.append(f"--{flag} {v}")
        return "study-server pendulum " + " ".join(args)

    def markdown(self, checks: dict[str, Check], gap: float, seconds: float) -> str:
        lines = [
            "# Pendulum: the variance proxy beside empowerment (paper Figure 2)",
            "",
            f"Command: `{self.command()}` (seed {self.seed}; {seconds:.0f} s cpu on one core).",
            "",
            f"![proxy (left) and empowerment (right)]({self.png_link()})",
            "",
            f"Pendulum m = 1 kg, l = 1 m, g = 9.81 m/s^2, damping {self.damping} 1/s; actions:"
            f" {self.levels} torques in [-{self.torque}, {self.torque}] N m, each held"
            f" {self.hold} s, {self.n_actions} per sequence (horizon"
            f" {self.hold * self.n_actions:g} s, {self.levels**self.n_actions} sequences)."
            f" Empowerment: Blahut-Arimoto capacity of the sequence -> final-state channel with"
            f" Gaussian noise sd {self.noise_theta} rad, {self.noise_omega} rad/s, binned at one"
            f" sd (widest bound gap left {gap:.3f} bits). Proxy: variance of the final"
            f" (unwrapped angle, angular velocity) of {self.proxy_sequences} random sequences"
            + (", each coordinate centred first." if self.proxy_centred else ", flattened.")
            + f" Grid {self.n_theta} x {self.n_omega} start states.",
            "",
            "## Check",
            "",
        ]
        for name, c in checks.items():
            lines += [f"**{NAMES[name]}**", "", *[f"- {x}" for x in c.lines], ""]
        ok = all(c.passed for c in checks.values())
        lines += [
            "Both peak at the upright position and are low below the separatrix: "
            + ("PASS" if ok else "FAIL"),
            "",
            READING,
        ]
        return "\n".join(lines) + "\n"


NAMES = {"proxy": "Proxy (variance)", "empowerment": "Empowerment (bits)"}

READING = """\
## How to read the check

"Peaks at the upright" means: among states at rest the upright scores highest, and it is in the
top 10% of the grid. The grid's maximum itself may sit on the band just above the separatrix
(its place is printed above): those states swing slowly past the upright within the horizon, so
small torques decide on which side they go over or fall back, as at the upright itself. "Low
below the separatrix": the mean below is lower than the mean above, and hanging at rest is in the
bottom 5%. The paper gives no parameters for its Figure 2: the torque, horizon, noise, bins and
grid here are our choices (docstring of `study_server/pendulum/landscape.py`). The proxy centres
each coordinate before taking the variance; the literal Algorithm 1 (`--no-proxy-centred`) adds
the squared difference of the angle's and the angular velocity's means, which depends on where
the pendulum is, not on how diverse its futures are.
"""


@dataclass(frozen=True)
class Check:
    passed: bool
    lines: tuple[str, ...]


def check(theta: np.ndarray, omega: np.ndarray, value: np.ndarray, e: np.ndarray) -> Check:
    """The text check of the module docstring for one landscape on the (theta, omega) grid."""
    j0 = int(np.argmin(np.abs(omega)))
    at_rest = value[:, j0]
    up = at_rest[[0, -1]].max()  # theta = -pi and +pi are both the upright
    down = at_rest[np.argmin(np.abs(theta))]
    i, j = np.unravel_index(np.argmax(value), value.shape)
    below = e < SEPARATRIX_ENERGY
    up_rank, down_rank = (value < up).mean(), (value < down).mean()
    peak = at_rest.max() == up and up_rank >= 0.9
    low = value[below].mean() < value[~below].mean() and down_rank <= 0.05
    where_max = (
        "the upright itself"
        if value[i, j] == up
        else f"theta = {theta[i]:+.2f} rad, omega = {omega[j]:+.2f} rad/s, energy"
        f" {e[i, j] / SEPARATRIX_ENERGY:.2f} x separatrix"
    )
    return Check(
        peak and low,
        (
            f"at rest, highest at the upright: {'yes' if at_rest.max() == up else 'NO'};"
            f" upright {up:.3g}, above {100 * up_rank:.1f}% of the grid"
            f" ({up / value.max() if value.max() else float('nan'):.2f} of the maximum)",
            f"maximum {value.max():.3g} at {where_max}",
            f"mean below the separatrix {value[below].mean():.3g}, above"
            f" {value[~below].mean():.3g}; hanging at rest {down:.3g}, above"
            f" {100 * down_rank:.1f}% of the grid",
            f"peaks at the upright: {'yes' if peak else 'NO'}; low below the separatrix:"
            f" {'yes' if low else 'NO'}",
        ),
    )


def plot(land: dict[str, np.ndarray], cfg: PendulumConfig, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    th, om = land["theta"], land["omega"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.3), constrained_layout=True)
    curve = np.linspace(-np.pi, np.pi, 400)
    sep = np.sqrt(2 * GRAVITY / LENGTH * (1 + np.cos(curve)))  # energy = separatrix energy
    for ax, key, label in (
        (axes[0], "proxy", "final-state variance (rad^2 and (rad/s)^2 mixed)"),
        (axes[1], "empowerment", "empowerment (bits)"),
    ):
        im = ax.pcolormesh(th, om, land[key].T, shading="nearest", cmap="viridis")
        fig.colorbar(im, ax=ax, label=label)
        ax.plot(curve, sep, "w--", curve, -sep, "w--", lw=0.8)
        ax.plot([-np.pi, np.pi], [0, 0], "o", mfc="none", mec="r", mew=1.5, ms=9, clip_on=False)
        ax.set_xlabel("angle theta (rad, 0 = hanging, ±pi = upright)")
        ax.set_ylabel("angular velocity omega (rad/s)")
    axes[0].set_title(
        "Proxy: final-state variance (Algorithm 1" + (", centred)" if cfg.proxy_centred else ")")
    )
    axes[1].set_title("Empowerment (Blahut-Arimoto)")
    fig.suptitle(
        f"Pendulum, horizon {cfg.hold * cfg.n_actions:g} s ({cfg.n_actions} x {cfg.hold:g} s,"
        f" torque ±{cfg.torque:g} N m); dashed: separatrix; red circles: upright at rest",
        fontsize=10,
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
