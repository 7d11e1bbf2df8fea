"""Per-step data of recorded episodes, from ``session.rrd`` (via the recorder's reader).

Recordings hold, per step, the observation *before* the step (normalised units) and the pose of
the lander and both legs *after* it (metres), and per episode its scene: terrain polyline, flags,
pad and the start pose (``docs/data-format.md``). ``EpisodeSteps`` gives the path as poses in
world metres: the start pose, then the pose after every step, so it ends where the lander did.

Older recordings (made before pose and scene were recorded) still read: their path is the
pre-step observations converted with the env's constants (one pose short, no legs), and their
terrain is *rebuilt* from the episode's env seed (``terrain_for_seed``) and accepted only when
its pad is where the recorded observation says it was. ``episode_terrain`` picks the recorded
terrain first and falls back to the rebuilt one only for such recordings.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from study_server.event_log import Kind
from study_server.lander.env import PAD_Y, SCALE, AveLunarLander, H, W
from study_server.provenance import sha256_file

if TYPE_CHECKING:  # load.py reads this module: only the type, no import circle
    from study_server.evaluation.load import Episode

LEG_DOWN_M = 18 / SCALE  # gymnasium's LEG_DOWN: obs y is measured from PAD_Y + LEG_DOWN / SCALE


class StepsError(Exception):
    """A recording cannot be read back."""


@dataclass(frozen=True)
class TerrainInfo:
    polyline: tuple[tuple[float, float], ...]
    flags: tuple[float, float]
    pad_y: float


@dataclass(frozen=True)
class EpisodeSteps:
    key: str
    ordinal: int  # the rrd's `episode` timeline value (0-based among completed episodes)
    # The path, one pose per row: after 0, 1, ... steps. With a recorded pose that is steps + 1
    # rows ending at the final pose (``final_pose``); for older recordings ``steps`` rows.
    x: np.ndarray  # m
    y: np.ndarray  # m
    angle: np.ndarray  # rad
    pad_x_obs: float  # observation index 8 (pad centre, normalised)
    human_action: np.ndarray  # per step: action i moved the lander from pose i to pose i + 1
    executed_action: np.ndarray
    keys: np.ndarray
    legs: np.ndarray | None = None  # (rows, 2, 3): env.legs[0], [1] (x m, y m, angle); NaN unknown
    terrain: TerrainInfo | None = None  # as recorded with the episode; None in older recordings
    final_pose: bool = False  # the path includes the pose after the last step

    @property
    def steps(self) -> int:
        return int(self.human_action.size)


@functools.lru_cache(maxsize=4)
def _read(path: str, mtime_ns: int, size: int):
    # Keyed on (path, mtime, size): the analysis reads each recording for the check and again
    # for the figures; a changed file is read afresh.
    from study_server.server.recorder import read_rrd

    try:
        with warnings.catch_warnings():
            # rerun warns before failing on a file cut short; the error says it once, better.
            warnings.simplefilter("ignore")
            return read_rrd(path)
    except Exception as e:  # rerun raises assorted types for truncated / foreign files
        raise StepsError(f"{type(e).__name__}: {e}") from None


def _read_both(rrd: str | Path):
    p = Path(rrd)
    try:
        st = p.stat()
    except OSError as e:
        raise StepsError(f"cannot stat {p}: {e.strerror}") from None
    return _read(str(p.resolve()), st.st_mtime_ns, st.st_size)


def read_steps(rrd: str | Path):
    """The recorder's per-step DataFrame of ``rrd`` (cached), or ``StepsError``."""
    return _read_both(rrd)[0]


def read_world(rrd: str | Path) -> dict[str, dict]:
    """The recorder's per-episode scenes of ``rrd`` (cached; older recordings have none)."""
    return _read_both(rrd)[1]


def episode_step_counts(rrd: str | Path) -> dict[str, int]:
    """Number of recorded steps per episode key."""
    df = read_steps(rrd)
    counts = df.groupby("episode_key", sort=True).size()
    return {str(k): int(v) for k, v in counts.items()}


def episode_steps(rrd: str | Path, key: str) -> EpisodeSteps:
    """One episode's path in world metres (with legs and final pose when recorded), actions."""
    from study_server.server.recorder import POSE_NAMES

    df = read_steps(rrd)
    rows = df[df["episode_key"] == key]
    if rows.empty:
        raise StepsError(f"{rrd}: no steps of episode {key}")
    rows = rows.sort_values("episode_step", kind="stable")
    world = read_world(rrd).get(key)
    pose = rows[list(POSE_NAMES)].to_numpy(np.float64)
    if not np.isnan(pose).any():
        start = np.asarray(world["start_pose"], dtype=np.float64) if world else None
        if start is None or start.shape != (len(POSE_NAMES),):
            start = np.full(len(POSE_NAMES), np.nan)  # only the lander, from the observation
            start[:3] = _obs_pose(rows.iloc[:1])[0]
        poses = np.vstack([start, pose])
        x, y, angle = poses[:, 0], poses[:, 1], poses[:, 2]
        legs, final = poses[:, 3:].reshape(-1, 2, 3), True
    else:  # recorded before the pose was: the pre-step observations, no legs
        x, y, angle = _obs_pose(rows).T
        legs, final = None, False
    terrain = None
    if world is not None:
        terrain = TerrainInfo(
            tuple((float(a), float(b)) for a, b in world["terrain"]),
            (float(world["flag_x"][0]), float(world["flag_x"][1])),
            float(world["pad_y"]),
        )
    return EpisodeSteps(
        key=key,
        ordinal=int(rows["episode"].iloc[0]),
        x=x,
        y=y,
        angle=angle,
        pad_x_obs=float(rows["pad_x"].iloc[0]),
        human_action=rows["human_action"].to_numpy(np.int64),
        executed_action=rows["executed_action"].to_numpy(np.int64),
        keys=rows["keys"].to_numpy(np.int64),
        legs=legs,
        terrain=terrain,
        final_pose=final,
    )


def _obs_pose(rows) -> np.ndarray:
    """(n, 3) lander x, y (m), angle from observation rows (normalised units)."""
    return np.column_stack(
        [
            rows["x"].to_numpy(np.float64) * (W / 2) + W / 2,
            rows["y"].to_numpy(np.float64) * (H / 2) + PAD_Y + LEG_DOWN_M,
            rows["angle"].to_numpy(np.float64),
        ]
    )


def episode_terrain(st: EpisodeSteps, seed: int | None) -> tuple[TerrainInfo | None, str]:
    """(terrain, where it came from) of an episode: ``"recorded"``; for recordings made before
    the terrain was recorded ``"rebuilt from seed"`` (checked against the recorded pad), or
    ``"none"`` when that check fails (the env changed since: no ground beats a wrong one)."""
    if st.terrain is not None:
        return st.terrain, "recorded"
    if seed is None:
        return None, "none"
    rebuilt = terrain_for_seed(seed)
    if terrain_matches(rebuilt, st.pad_x_obs):
        return rebuilt, "rebuilt from seed"
    return None, "none"


@functools.lru_cache(maxsize=512)
def terrain_for_seed(seed: int) -> TerrainInfo:
    """The terrain the env builds for ``seed`` (the same call the session makes per episode).

    Only a fallback for recordings without a recorded terrain (``episode_terrain``).
    """
    env = AveLunarLander(solo=False)
    env.reset(seed=int(seed))
    info = TerrainInfo(
        tuple((float(x), float(y)) for x, y in env.terrain),
        (float(env.helipad_x1), float(env.helipad_x2)),
        float(PAD_Y),
    )
    env.close()
    return info


def terrain_matches(terrain: TerrainInfo, pad_x_obs: float) -> bool:
    """Whether the rebuilt terrain's pad is where the recorded observation says it was."""
    centre_m = (terrain.flags[0] + terrain.flags[1]) / 2
    return abs((centre_m - W / 2) / (W / 2) - pad_x_obs) < 1e-4


def episode_sources(
    pdir: Path, rrd: Path, episodes: Sequence[Episode], events: list[dict]
) -> tuple[dict[str, Path], list[str]]:
    """Where each episode's steps are, checking their count against the event log.

    ``session.rrd`` is rebuilt at each block's end and when the session closes; a server killed
    before that rebuild leaves it short of that block's episodes while each ``rrd/<key>.rrd``
    (written before the ``episode_end`` event, its sha256 in the event) is complete. Such
    episodes are read from their own file, with a warning; an episode in neither file is
    corruption: ``StepsError`` with the reason.
    """
    try:
        counts = episode_step_counts(rrd)
    except StepsError as e:
        raise StepsError(f"session.rrd unreadable: {e}") from None
    ends = {e.get("episode_key"): e for e in events if e.get("type") == Kind.EPISODE_END}
    sources: dict[str, Path] = {}
    warnings: list[str] = []
    for ep in episodes:
        where = f"episode {ep.key} (block {ep.block} episode {ep.episode})"
        if ep.key is None:
            raise StepsError(
                f"episode_end of block {ep.block} episode {ep.episode} has no episode_key",
            )
        got, src = counts.get(ep.key), rrd
        if got is None:
            rel = ends.get(ep.key, {}).get("rrd")
            own = pdir / rel if rel else None
            if own is None or not own.is_file():
                raise StepsError(f"no recorded steps of {where}")
            if sha256_file(own) != ends[ep.key].get("rrd_sha256"):
                raise StepsError(f"{rel}: sha256 differs from its episode_end event")
            try:
                got = episode_step_counts(own).get(ep.key)
            except StepsError as e:
                raise StepsError(f"{rel} unreadable: {e}") from None
            src = own
            warnings.append(f"session.rrd lacks {where} (not rebuilt?); read from {rel}")
        if got != ep.steps:
            raise StepsError(f"{src.name} has {got} steps of {where}, events.jsonl says {ep.steps}")
        sources[ep.key] = src
    return sources, warnings
