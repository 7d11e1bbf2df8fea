"""The report's figures (matplotlib, Agg backend, PNG with stable bytes).

Each function takes plain arrays / tidy rows and a path and writes one PNG. They know nothing
about folders or file formats, so they can be tested on synthetic arrays.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: the analysis and `replay --png` run without a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from study_server.lander.geometry import BODY, FLAG_POLE_M, PENNANT, leg_outlines  # noqa: E402

# Colours per condition role, fixed so every figure agrees (colour-blind safe pair + grey).
COLOURS = {"practice": "#7f7f7f", "noemp": "#d95f02", "emp": "#1b9e77"}
FALLBACK = ("#7570b3", "#e7298a", "#66a61e", "#e6ab02")
OUTCOME_COLOURS = {
    "success": "#1b9e77",
    "crash": "#d62728",
    "off_screen": "#9467bd",
    "timeout": "#7f7f7f",
    "asleep_off_pad": "#8c564b",
}
# The discrete actions in words (env.py's table): side engine push direction, main engine on.
ACTION_NAMES = ("left", "none", "right", "main+left", "main", "main+right")
DPI = 100
# Stable bytes: no software/version string in the PNG (matplotlib writes no timestamp for PNG).
PNG_METADATA = {"Software": None}

# Lunar Lander geometry (gymnasium's constants, in pixels at SCALE 30 px/m) for drawing frames.
SCALE = 30.0
LANDER_POLY = BODY[:-1]  # the body polygon (m), body coordinates
WORLD_W, WORLD_H = 600 / SCALE, 400 / SCALE


def colour(condition: str, i: int = 0) -> str:
    return COLOURS.get(condition, FALLBACK[i % len(FALLBACK)])


def _save(fig: plt.Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, metadata=PNG_METADATA)
    plt.close(fig)
    return path


def _offset(k: int, n: int) -> float:
    """A small fixed x offset for participant ``k`` of ``n``: equal values stay visible, and the
    figure stays deterministic (no random jitter)."""
    return (k - (n - 1) / 2) * min(0.04, 0.5 / max(1, n))


def success_by_condition(
    rates: Mapping[str, Mapping[str, float]],
    conditions: Sequence[str],
    names: Mapping[str, str],
    path: Path,
) -> Path:
    """Success % per condition, one grey line per participant, mean +/- sd on top.

    ``rates[pid][condition]`` is a percentage; a participant lacking a condition is drawn only
    where it has data. ``names`` maps condition -> axis label.
    """
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    xs = np.arange(len(conditions))
    pids = sorted(rates)
    for k, pid in enumerate(pids):
        ys = [rates[pid].get(c, np.nan) for c in conditions]
        ax.plot(
            xs + _offset(k, len(pids)), ys, color="0.6", lw=1, marker="o", ms=3, alpha=0.8, zorder=1
        )
    for i, c in enumerate(conditions):
        vals = np.array([rates[p][c] for p in sorted(rates) if c in rates[p]], dtype=float)
        if vals.size:
            sd = vals.std(ddof=1) if vals.size > 1 else 0.0
            ax.errorbar(
                i,
                vals.mean(),
                yerr=sd,
                color=colour(c, i),
                marker="s",
                ms=8,
                capsize=6,
                lw=2,
                zorder=3,
            )
    ax.set_xticks(xs, [names.get(c, c) for c in conditions])
    ax.set_xlim(-0.5, len(conditions) - 0.5)
    ax.set_ylim(-3, 103)
    ax.set_ylabel("successful landings (%)")
    ax.set_title(f"Success per condition (n = {len(rates)}; mean $\\pm$ sd)")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def learning_curves(
    success: Mapping[str, Mapping[str, Sequence[bool]]],
    conditions: Sequence[str],
    names: Mapping[str, str],
    path: Path,
    window: int = 5,
) -> Path:
    """Success over episodes per condition: mean across participants, moving average.

    ``success[condition][pid]`` is that participant's outcomes in play order (True = landed).
    The thin line is the per-episode mean over participants, the thick one its centred moving
    average over ``window`` episodes (shorter at the ends).
    """
    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    for i, c in enumerate(conditions):
        runs = [np.asarray(v, dtype=float) for _, v in sorted(success.get(c, {}).items())]
        if not runs:
            continue
        length = max(r.size for r in runs)
        grid = np.full((len(runs), length), np.nan)
        for j, r in enumerate(runs):
            grid[j, : r.size] = r
        counts = np.sum(~np.isnan(grid), axis=0)
        mean = 100 * np.nansum(grid, axis=0) / np.maximum(counts, 1)
        ep = np.arange(1, length + 1)
        w = max(1, min(window, length))
        half = w // 2
        smooth = np.array([mean[max(0, k - half) : k + w - half].mean() for k in range(length)])
        col = colour(c, i)
        ax.plot(ep, mean, color=col, lw=0.8, alpha=0.45)
        ax.plot(ep, smooth, color=col, lw=2.2, label=f"{names.get(c, c)} (n = {len(runs)})")
    ax.set_xlabel("episode within block")
    ax.set_ylabel("participants landing (%)")
    ax.set_ylim(-3, 103)
    ax.set_title(f"Learning curves (thick: moving average over {window} episodes)")
    ax.grid(alpha=0.3)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def survey_answers(
    items: Sequence[tuple[str, str]],
    answers: Mapping[str, Mapping[str, Mapping[str, int]]],
    conditions: Sequence[str],
    names: Mapping[str, str],
    comparison: Sequence[tuple[str, str]],
    comparison_answers: Mapping[str, Mapping[str, int]],
    path: Path,
    scale: int = 7,
) -> Path:
    """Likert answers per item and copilot: one panel per item, paired dots joined per person.

    ``items`` is (id, text) in protocol order; ``answers[item][condition][pid]``;
    ``comparison_answers[item][pid]`` for the comparison items, drawn as histograms.
    """
    panels = len(items) + (1 if comparison else 0)
    ncol = 4
    nrow = max(1, math.ceil(panels / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.1 * ncol, 2.7 * nrow), squeeze=False)
    flat = axes.ravel()
    xs = np.arange(len(conditions))
    for ax, (item, text) in zip(flat, items, strict=False):
        by = answers.get(item, {})
        pids = sorted(set().union(*[set(by.get(c, {})) for c in conditions]) if by else [])
        for k, pid in enumerate(pids):
            ys = [by.get(c, {}).get(pid, np.nan) for c in conditions]
            ax.plot(
                xs + _offset(k, len(pids)), ys, color="0.65", lw=0.8, marker="o", ms=3, zorder=1
            )
        for i, c in enumerate(conditions):
            vals = list(by.get(c, {}).values())
            if vals:
                ax.plot(i, np.mean(vals), marker="_", ms=28, mew=3, color=colour(c, i), zorder=3)
        ax.set_xticks(xs, [names.get(c, c) for c in conditions], fontsize=8)
        ax.set_xlim(-0.6, len(conditions) - 0.4)
        ax.set_ylim(0.5, scale + 0.5)
        ax.set_yticks(range(1, scale + 1))
        ax.set_title(_wrap(text, 34), fontsize=7.5)
        ax.grid(axis="y", alpha=0.3)
    if comparison:
        ax = flat[len(items)]
        width = 0.8 / len(comparison)
        for j, (item, _text) in enumerate(comparison):
            vals = list(comparison_answers.get(item, {}).values())
            counts = [vals.count(v) for v in range(1, scale + 1)]
            ax.bar(
                np.arange(1, scale + 1) + (j - (len(comparison) - 1) / 2) * width,
                counts,
                width=width,
                label=item,
                color=FALLBACK[j % len(FALLBACK)],
            )
        ax.set_xticks(range(1, scale + 1))
        ax.set_xlabel("answer (higher = favours the emp copilot)", fontsize=7.5)
        ax.set_ylabel("participants", fontsize=8)
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_title("Comparison items", fontsize=8)
        ax.legend(fontsize=7)
    for ax in flat[panels:]:
        ax.axis("off")
    fig.suptitle(f"Survey answers (1 = strongly disagree, {scale} = strongly agree; bar = mean)")
    fig.tight_layout()
    return _save(fig, path)


def _wrap(text: str, width: int) -> str:
    words, lines, line = text.split(), [], ""
    for w in words:
        if line and len(line) + 1 + len(w) > width:
            lines.append(line)
            line = w
        else:
            line = f"{line} {w}".strip()
    return "\n".join([*lines, line])


@dataclass(frozen=True)
class Path2D:
    """One episode's lander path in world metres, for the trajectory overlays.

    One row per pose (after 0, 1, ... steps; with a recorded pose the last row is the pose after
    the last step). ``legs`` (rows, 2, 3): both legs' (x, y, angle), NaN where unknown; None for
    recordings without them (then only the body is drawn).
    """

    title: str
    x: np.ndarray
    y: np.ndarray
    angle: np.ndarray
    outcome: str
    terrain: Sequence[tuple[float, float]] | None = None  # polyline [(x, y)], m
    flags: tuple[float, float] | None = None  # pad x1, x2 (m)
    pad_y: float | None = None
    extra: dict = field(default_factory=dict)
    legs: np.ndarray | None = None
    steps: int | None = None  # steps taken (default: one per row)

    def upto(self, i: int, title: str) -> Path2D:
        """The path up to and including pose ``i``, no outcome (a filmstrip snapshot)."""
        legs = self.legs[: i + 1] if self.legs is not None else None
        return Path2D(
            title, self.x[: i + 1], self.y[: i + 1], self.angle[: i + 1], "", self.terrain,
            self.flags, self.pad_y, legs=legs,
        )  # fmt: skip


def path_from_steps(title: str, outcome: str, st, terrain, extra: dict | None = None) -> Path2D:
    """The drawable path of an episode's recorded steps (``steps.EpisodeSteps``) on ``terrain``
    (``steps.TerrainInfo`` or None when unknown)."""
    return Path2D(
        title, st.x, st.y, st.angle, outcome,
        terrain.polyline if terrain else None,
        terrain.flags if terrain else None,
        terrain.pad_y if terrain else None,
        extra or {}, legs=st.legs, steps=st.steps,
    )  # fmt: skip


def lander_outline(x: float, y: float, angle: float) -> np.ndarray:
    """The lander body polygon (m) at pose (x, y, angle), as Box2D places it."""
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    return LANDER_POLY @ rot.T + np.array([x, y])


def leg_polygons(legs: np.ndarray) -> list[np.ndarray]:
    """Both legs' boxes (m) of one pose's ``legs`` (2, 3); none when a leg's pose is unknown."""
    legs = np.asarray(legs, dtype=np.float64)
    if np.isnan(legs).any():
        return []
    pose = np.concatenate([[0.0, 0.0, 0.0], legs.reshape(-1)])
    return list(leg_outlines(pose[None])[0])


def draw_episode(
    ax: plt.Axes,
    ep: Path2D,
    frames_every: int | None = None,
    frames: bool = True,
    only_last: bool = False,
) -> None:
    """Terrain, flags, the path coloured by time and lander frames along it (paper Figure 3).

    ``frames_every`` steps between drawn frames; default: about 25 frames per episode.
    ``only_last`` draws just the lander's last pose (a filmstrip snapshot).
    """
    if ep.terrain:
        tx, ty = zip(*ep.terrain, strict=True)
        ax.fill_between(tx, ty, 0, color="0.85", zorder=0)
        ax.plot(tx, ty, color="0.35", lw=1, zorder=1)
    if ep.flags is not None:
        fy = ep.pad_y if ep.pad_y is not None else WORLD_H / 4
        for fx in ep.flags:
            ax.plot([fx, fx], [fy, fy + FLAG_POLE_M], color="0.2", lw=1, zorder=2)
            ax.fill(PENNANT[:-1, 0] + fx, PENNANT[:-1, 1] + fy, color="#e6ab02", zorder=2)
    n = len(ep.x)
    if n == 0:
        return
    pts = np.column_stack([ep.x, ep.y])
    if n > 1:
        seg = np.stack([pts[:-1], pts[1:]], axis=1)
        lc = LineCollection(seg, cmap="viridis", lw=1.2, zorder=3)
        lc.set_array(np.linspace(0, 1, n - 1))
        ax.add_collection(lc)
    if frames:
        every = frames_every if frames_every is not None else max(1, n // 25)
        idx = [n - 1] if only_last else list(range(0, n, max(1, every)))
        if idx[-1] != n - 1:
            idx.append(n - 1)
        # Older frames fainter, the last one (the final pose) solid: overlap shows where the
        # lander was slow. Each frame is the body and, when recorded, both legs at their poses.
        alphas = np.linspace(0.15, 0.9, len(idx)) if len(idx) > 1 else np.array([0.9])
        polys, face, edge = [], [], []
        for i, a in zip(idx, alphas, strict=True):
            parts = [lander_outline(ep.x[i], ep.y[i], ep.angle[i])]
            if ep.legs is not None:
                parts += leg_polygons(ep.legs[i])
            polys += parts
            face += [(0.5, 0.4, 0.8, a * 0.5)] * len(parts)
            edge += [(0.2, 0.1, 0.5, a)] * len(parts)
        ax.add_collection(PolyCollection(polys, facecolors=face, edgecolors=edge, lw=0.6, zorder=4))
    if ep.outcome:
        ax.plot(
            ep.x[-1:],
            ep.y[-1:],
            marker="x",
            color=OUTCOME_COLOURS.get(ep.outcome, "k"),
            ms=7,
            mew=2,
            zorder=5,
        )
    ax.set_xlim(0, WORLD_W)
    # The lander starts at the top edge (y = H) and may climb above it: keep it in the frame.
    ax.set_ylim(0, max(WORLD_H + 0.8, float(np.max(ep.y)) + 0.8))
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(ep.title, fontsize=8, color=OUTCOME_COLOURS.get(ep.outcome, "k"))


def trajectories(rows: Sequence[tuple[str, Sequence[Path2D]]], title: str, path: Path) -> Path:
    """A grid: one row per condition (label, episodes), one panel per episode."""
    ncol = max([len(eps) for _, eps in rows] + [1])
    nrow = max(1, len(rows))
    fig, axes = plt.subplots(nrow, ncol, figsize=(2.6 * ncol, 2.0 * nrow + 0.5), squeeze=False)
    for r, (label, eps) in enumerate(rows):
        for k in range(ncol):
            ax = axes[r, k]
            if k < len(eps):
                draw_episode(ax, eps[k])
            else:
                ax.axis("off")
        axes[r, 0].set_ylabel(label, fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def filmstrip(ep: Path2D, frames: int, title: str, path: Path, ncol: int = 4) -> Path:
    """An episode as ``frames`` snapshots (lander pose, path so far) plus the whole overlay.

    Snapshot ``i`` is the pose after ``i`` steps, captioned with the actions of the step that
    led to it; with a recorded final pose the last snapshot is where the episode ended.
    """
    n = len(ep.x)
    steps = ep.steps if ep.steps is not None else n
    k = max(1, min(frames, n))
    picks = sorted({int(round(v)) for v in np.linspace(0, max(n - 1, 0), k)})
    panels = len(picks) + 1
    ncol = min(ncol, panels)
    nrow = math.ceil(panels / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.9 * nrow + 0.4), squeeze=False)
    flat = axes.ravel()
    human, executed = ep.extra.get("human_action"), ep.extra.get("executed_action")
    for ax, i in zip(flat, picks, strict=False):
        acts = "\n(start)"
        if human is not None and executed is not None and 1 <= i <= len(human):
            h, e = ACTION_NAMES[int(human[i - 1])], ACTION_NAMES[int(executed[i - 1])]
            acts = f"\nhuman {h}, executed {e}"
        draw_episode(ax, ep.upto(i, f"after {i} steps{acts}"), only_last=True)
    whole = Path2D(
        f"all {steps} steps: {ep.outcome}",
        ep.x,
        ep.y,
        ep.angle,
        ep.outcome,
        ep.terrain,
        ep.flags,
        ep.pad_y,
        legs=ep.legs,
    )
    draw_episode(flat[len(picks)], whole)
    for ax in flat[panels:]:
        ax.axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)
