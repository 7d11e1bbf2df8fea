"""Per-step data of recorded episodes, from ``session.rrd`` (via the recorder's reader).

The recording holds each step's observation *before* the step (normalised units); the drawing
code wants world metres, so ``EpisodeSteps`` converts with the env's own constants. The terrain
is not in the recording, but it is a pure function of the episode's env seed (the ``seed`` of
its ``episode_end`` event), so ``terrain_for_seed`` rebuilds it exactly with the env itself and
checks it against the pad position the recording does hold.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study_server.lander.env import PAD_Y, SCALE, AveLunarLander, H, W

LEG_DOWN_M = 18 / SCALE  # gymnasium's LEG_DOWN: obs y is measured from PAD_Y + LEG_DOWN / SCALE


class StepsError(Exception):
    """A recording cannot be read back."""


@dataclass(frozen=True)
class EpisodeSteps:
    key: str
    ordinal: int  # the rrd's `episode` timeline value (0-based among completed episodes)
    x: np.ndarray  # m
    y: np.ndarray  # m
    angle: np.ndarray  # rad
    pad_x_obs: float  # observation index 8 (pad centre, normalised)
    human_action: np.ndarray
    executed_action: np.ndarray
    keys: np.ndarray

    @property
    def steps(self) -> int:
        return int(self.x.size)


@functools.lru_cache(maxsize=4)
def _read(path: str, mtime_ns: int, size: int):
    # Keyed on (path, mtime, size): the analysis reads each recording for the check and again
    # for the figures; a changed file is read afresh.
    from study_server.server.recorder import read_rrd_steps

    try:
        with warnings.catch_warnings():
            # rerun warns before failing on a file cut short; the error says it once, better.
            warnings.simplefilter("ignore")
            return read_rrd_steps(path)
    except Exception as e:  # rerun raises assorted types for truncated / foreign files
        raise StepsError(f"{type(e).__name__}: {e}") from None


def read_steps(rrd: str | Path):
    """The recorder's per-step DataFrame of ``rrd`` (cached), or ``StepsError``."""
    p = Path(rrd)
    try:
        st = p.stat()
    except OSError as e:
        raise StepsError(f"cannot stat {p}: {e.strerror}") from None
    return _read(str(p.resolve()), st.st_mtime_ns, st.st_size)


def episode_step_counts(rrd: str | Path) -> dict[str, int]:
    """Number of recorded steps per episode key."""
    df = read_steps(rrd)
    counts = df.groupby("episode_key", sort=True).size()
    return {str(k): int(v) for k, v in counts.items()}


def episode_steps(rrd: str | Path, key: str) -> EpisodeSteps:
    """One episode's path in world metres and its actions."""
    df = read_steps(rrd)
    rows = df[df["episode_key"] == key]
    if rows.empty:
        raise StepsError(f"{rrd}: no steps of episode {key}")
    rows = rows.sort_values("episode_step", kind="stable")
    return EpisodeSteps(
        key=key,
        ordinal=int(rows["episode"].iloc[0]),
        x=rows["x"].to_numpy(np.float64) * (W / 2) + W / 2,
        y=rows["y"].to_numpy(np.float64) * (H / 2) + PAD_Y + LEG_DOWN_M,
        angle=rows["angle"].to_numpy(np.float64),
        pad_x_obs=float(rows["pad_x"].iloc[0]),
        human_action=rows["human_action"].to_numpy(np.int64),
        executed_action=rows["executed_action"].to_numpy(np.int64),
        keys=rows["keys"].to_numpy(np.int64),
    )


@dataclass(frozen=True)
class TerrainInfo:
    polyline: tuple[tuple[float, float], ...]
    flags: tuple[float, float]
    pad_y: float


@functools.lru_cache(maxsize=512)
def terrain_for_seed(seed: int) -> TerrainInfo:
    """The terrain the env builds for ``seed`` (the same call the session makes per episode)."""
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
