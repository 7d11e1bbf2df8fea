"""The rerun recordings' layout, written and read here only (``docs/data-format.md``).

Entity paths ``/meta`` (static), ``/episode``, ``/obs``, ``/pose``, ``/action``, ``/reward``,
``/emp_bonus``, ``/timing``, ``/step_interval`` (for the viewer), and the game in 2D under
``/world`` (``terrain``, ``pad``, ``flags`` at each episode's first step; ``lander`` and ``legs``
at every step); timelines ``step`` (global step counter over the participant's episodes),
``episode`` (0-based ordinal of the episode among the participant's completed episodes),
``episode_step`` (the step within the episode) and ``server_time``. One episode is one recording
(``send_episode`` into a stream that ``log_meta`` began); ``session.rrd`` is the episodes' chunks
in order. The readers (``read_rrd``, ``read_rrd_steps``, ``read_rrd_world``, ``read_rrd_views``)
give back what was sent, older recordings (no pose, no scene) included; ``check_rrd`` is the
test a file must pass before it replaces one. Also here: ``StepRecord``, one step as recorded,
and its JSON line in the partial-episode journal (``step_json``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from study_server.lander.env import H, W
from study_server.lander.geometry import body_outlines, flag_strips, leg_outlines
from study_server.writes import dumps

APPLICATION_ID = "study-server"
OBS_NAMES = ("x", "y", "vx", "vy", "angle", "angular_velocity", "leg_left", "leg_right", "pad_x")
# After the step, metres / radians (game_loop.read_pose); leg0 = env.legs[0], on the +x side.
POSE_NAMES = (
    "lander_x", "lander_y", "lander_angle", "leg0_x", "leg0_y", "leg0_angle",
    "leg1_x", "leg1_y", "leg1_angle",
)  # fmt: skip
ACTION_NAMES = ("keys", "human_action", "copilot_action", "executed_action")
REWARD_NAMES = ("reward", "copilot_reward")
TIMING_NAMES = ("frame_seq", "client_ms", "server_t")
STEP_ENTITIES = ("/obs", "/pose", "/action", "/reward", "/emp_bonus", "/timing")
SERIES = (
    ("/obs", OBS_NAMES),
    ("/pose", POSE_NAMES),
    ("/action", ACTION_NAMES),
    ("/reward", REWARD_NAMES),
    ("/emp_bonus", ("emp_bonus",)),
    ("/timing", TIMING_NAMES),
)
# Derived for the viewer's timing panel only (the readers recompute it from /timing's server_t):
# ms since the previous step of the episode on the server's clock, NaN at the first step.
INTERVAL_ENTITY, INTERVAL_NAMES = "/step_interval", ("step_ms",)
# Colours of the 2D view (those of the page, web/scene.py).
WORLD_STYLE = {
    "/world/terrain": ((215, 215, 215), 0.04),
    "/world/pad": ((230, 171, 2), 0.06),
    "/world/flags": ((230, 171, 2), 0.03),
    "/world/lander": ((128, 102, 230), 0.03),
    "/world/legs": ((110, 90, 205), 0.02),
}


@dataclass(slots=True)
class StepRecord:
    """One game-loop step as recorded (``None`` where a value does not exist, e.g. solo play)."""

    step: int  # step within the episode, 0-based
    frame_seq: int  # the frame the participant saw when the keys were read
    client_ms: float  # browser timestamp of the key state used (ms), NaN for scripted input
    obs: np.ndarray  # (9,) observation before the step (not mutated afterwards)
    keys: int  # key mask held (bit 1 Up, 2 Left, 4 Right)
    human_action: int  # the pilot's discrete action from the keys
    copilot_action: int | None  # the copilot's own choice; None without a copilot
    executed_action: int  # what the env executed after control sharing
    reward: float  # env reward of this step
    emp_bonus: float | None  # raw empowerment bonus (before c_emp); None when not computed
    copilot_reward: float | None  # reward the copilot trains on; None without a copilot
    server_t: float  # unix time (s) at which the step was taken
    # Lander and legs (x, y, angle) *after* the step (POSE_NAMES); None: not known (NaN in rrd).
    pose: tuple[float, ...] | None = None


_STEP_FIELDS = tuple(f.name for f in fields(StepRecord))


def step_json(st: StepRecord) -> dict:
    """The step as one line of ``rrd/<episode_key>.partial.jsonl``."""
    # Field by field, not dataclasses.asdict: its recursive deep copy was most of the worker's
    # per-step time, and that time holds the GIL the game loop needs.
    d = {name: getattr(st, name) for name in _STEP_FIELDS}
    d["obs"] = np.asarray(st.obs, dtype=np.float64).tolist()
    return d


def _f(x: float | None) -> float:
    return float("nan") if x is None else float(x)


def _is_plain(v: Any) -> bool:
    return isinstance(v, (str, int, float, bool, type(None), list, dict, np.generic))


def blueprint():
    """The default view: the game in 2D beside observation, actions, rewards and bonus over time."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            # Origin "/" so that /world's y-flip applies (rerun's 2D views draw y down).
            rrb.Spatial2DView(
                origin="/",
                contents="/world/**",
                name="game",
                visual_bounds=rrb.VisualBounds2D(x_range=[-0.5, W + 0.5], y_range=[-2.0, H + 0.5]),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/obs", name="observation"),
                rrb.TimeSeriesView(origin="/action", name="actions"),
                rrb.Horizontal(
                    rrb.TimeSeriesView(origin="/reward", name="reward"),
                    rrb.TimeSeriesView(origin="/emp_bonus", name="empowerment bonus"),
                ),
                # Intervals, not /timing's epoch values (which make a flat line at 1.7e9).
                rrb.TimeSeriesView(origin=INTERVAL_ENTITY, name="step interval (ms)"),
                row_shares=[2, 1, 1, 1],
            ),
            column_shares=[1, 1],
        ),
        rrb.TimePanel(timeline="step"),
        collapse_panels=False,
    )


def log_meta(s, record, protocol) -> None:
    """The static part of a participant's recording: ``/meta`` (who, which protocol and code),
    the series' names, the 2D view's y-flip and colours."""
    import rerun as rr

    r, p = record, protocol
    s.log(
        "/meta",
        rr.AnyValues(
            participant_id=r.id,
            order=list(r.order),
            labels=[f"{c}={lab}" for c, lab in r.labels.items()],
            protocol_name=r.protocol_name,
            protocol_sha256=r.protocol_sha256,
            code_version=r.code_version,
            created=r.created,
            seeds=[f"{k}={v}" for k, v in r.seeds.items()],
            protocol_file_sha256=p.sha256,
        ),
        static=True,
    )
    for entity, names in (*SERIES, (INTERVAL_ENTITY, INTERVAL_NAMES)):
        s.log(entity, rr.SeriesLines(names=list(names)), static=True)
    # World metres, y up; rerun's 2D views draw y down, so the view (origin "/") flips it.
    s.log("/world", rr.Transform3D(translation=[0.0, H, 0.0], scale=[1.0, -1.0, 1.0]), static=True)
    for entity, (colour, radius) in WORLD_STYLE.items():
        s.log(entity, rr.LineStrips2D.from_fields(colors=[colour], radii=[radius]), static=True)


def send_episode(
    s,
    key: str,
    steps: list[StepRecord],
    summary: dict,
    world: dict | None,
    step0: int,
    ordinal: int,
) -> None:
    """One episode into ``s``: ``/episode`` (key, summary, scene) at its first step, then every
    step's columns (global steps from ``step0``; ``ordinal`` on the ``episode`` timeline)."""
    import rerun as rr

    n = len(steps)
    gsteps = np.arange(step0, step0 + n, dtype=np.int64)
    first = [rr.TimeColumn("step", sequence=gsteps[:1] if n else [step0])]
    first.append(rr.TimeColumn("episode", sequence=[ordinal]))
    values = {
        "episode_key": [key],
        "summary": [dumps({k: v for k, v in summary.items() if _is_plain(v)})],
    }
    if world is not None:
        values["world"] = [dumps(world)]
        _send_scene(s, first, world)
    s.send_columns("/episode", indexes=first, columns=rr.AnyValues.columns(**values))
    if not n:
        return
    ep_steps = np.array([st.step for st in steps], dtype=np.int64)
    server_t = np.array([st.server_t for st in steps], dtype=np.float64)

    def at(sel=slice(None)) -> list:
        return [
            rr.TimeColumn("step", sequence=gsteps[sel]),
            rr.TimeColumn("episode", sequence=np.full(n, ordinal, dtype=np.int64)[sel]),
            rr.TimeColumn("episode_step", sequence=ep_steps[sel]),
            rr.TimeColumn("server_time", timestamp=server_t[sel]),
        ]

    index = at()
    obs = np.stack([np.asarray(st.obs, dtype=np.float64).reshape(-1) for st in steps])
    nan_pose = (float("nan"),) * len(POSE_NAMES)
    pose = np.array([st.pose or nan_pose for st in steps], dtype=np.float64)
    actions = [
        (st.keys, st.human_action, _f(st.copilot_action), st.executed_action) for st in steps
    ]
    cols = {
        "/obs": obs,
        "/pose": pose,
        "/action": np.array(actions, dtype=np.float64),
        "/reward": np.array([(st.reward, _f(st.copilot_reward)) for st in steps], dtype=np.float64),
        "/emp_bonus": np.array([[_f(st.emp_bonus)] for st in steps], dtype=np.float64),
        "/timing": np.array(
            [(st.frame_seq, st.client_ms, st.server_t) for st in steps], dtype=np.float64
        ),
        INTERVAL_ENTITY: np.diff(server_t, prepend=np.nan).reshape(-1, 1) * 1000.0,
    }
    for entity, arr in cols.items():
        width = arr.shape[1]
        s.send_columns(
            entity,
            indexes=index,
            columns=rr.Scalars.columns(scalars=arr.reshape(-1)).partition([width] * n),
        )
    known = np.flatnonzero(~np.isnan(pose).any(axis=1))
    if known.size:  # the bodies for the 2D view, at the steps whose pose was recorded
        m = int(known.size)
        # One (strips, points, 2) array each: 40 times faster in rerun than a list.
        bodies = body_outlines(pose[known])
        legs = leg_outlines(pose[known]).reshape(2 * m, -1, 2)
        for entity, strips, per_step in (("/world/lander", bodies, 1), ("/world/legs", legs, 2)):
            lengths = np.full(m, per_step, dtype=np.int32)
            s.send_columns(
                entity,
                indexes=at(known),
                columns=rr.LineStrips2D.columns(strips=strips).partition(lengths),
            )


def _send_scene(s, first: list, world: dict) -> None:
    """Terrain, pad and flags of one episode at its first step (the 2D view's backdrop)."""
    import rerun as rr

    (x1, x2), pad_y = world["flag_x"], float(world["pad_y"])
    scene = {
        "/world/terrain": [np.asarray(world["terrain"], dtype=np.float64)],
        "/world/pad": [np.array([(x1, pad_y), (x2, pad_y)], dtype=np.float64)],
        "/world/flags": flag_strips((x1, x2), pad_y),
    }
    for entity, strips in scene.items():
        s.send_columns(
            entity,
            indexes=first,
            columns=rr.LineStrips2D.columns(strips=strips).partition([len(strips)]),
        )


def check_rrd(path: Path) -> None:
    """Raise unless ``path`` reads back with rerun's reader as a whole recording (its footer, which
    rerun writes last, is there; a file cut short has none)."""
    import rerun as rr

    reader = rr.chunk.RrdReader(path)  # a torn frame raises here
    reader.store()  # raises without the footer (no warnings filter: that would be process-wide)
    if not reader.recordings():
        raise ValueError("no recording in it")


def read_rrd_views(path: str | Path) -> dict[str, tuple[str, str, str]]:
    """The views of the blueprint(s) in a recording or a ``.rbl`` (what a viewer saved as its
    active layout): {view name: (kind, e.g. ``2D``, origin, contents query)}."""
    import rerun as rr

    reader = rr.chunk.RrdReader(path)
    fields: dict[str, dict[str, str]] = {}
    for entry in reader.blueprints():
        for chunk in reader.stream(store=entry):
            parts = chunk.entity_path.split("/")  # "", "view", id[, "ViewContents"]
            if len(parts) < 3 or parts[1] != "view":
                continue
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                values = [v for v in batch.column(name).to_pylist() if v]
                if values and name.rsplit(":", 1)[-1] in _VIEW_FIELDS:
                    fields.setdefault(parts[2], {})[name.rsplit(":", 1)[-1]] = str(values[-1][0])
    return {
        f["display_name"]: (
            f.get("class_identifier", ""),
            f.get("space_origin", ""),
            f.get("query", ""),
        )
        for f in fields.values()
        if "display_name" in f
    }


_VIEW_FIELDS = ("display_name", "class_identifier", "space_origin", "query")


def read_rrd_steps(path: str | Path):
    """Per-step rows of a recording (a ``session.rrd`` or one ``rrd/<key>.rrd``), as pandas.

    Columns: ``step``, ``episode``, ``episode_step``, ``episode_key``, one column per
    observation dimension (``x`` ... ``pad_x``), the pose after the step (``lander_x`` ...
    ``leg1_angle``; NaN in recordings made before it was recorded), ``keys``, ``human_action``,
    ``copilot_action``, ``executed_action``, ``reward``, ``copilot_reward``, ``emp_bonus``,
    ``frame_seq``, ``client_ms``, ``server_t``. Rows are sorted by ``step``; missing values NaN.
    """
    return read_rrd(path)[0]


def read_rrd_world(path: str | Path) -> dict[str, dict]:
    """Each episode's recorded scene, by episode key: ``terrain`` ([[x, y], ...] m), ``flag_x``
    ([x1, x2]), ``pad_y``, ``pad_chunk``, ``start_pose`` (``POSE_NAMES``, before the first step).

    Episodes recorded before the scene was (older recordings) are absent from the dict.
    """
    return read_rrd(path)[1]


def read_rrd(path: str | Path):
    """(``read_rrd_steps``, ``read_rrd_world``) of one recording, read from disk once."""
    import rerun as rr

    store = rr.chunk.RrdReader(path).stream().collect()
    episodes = _episode_values(store)
    world = {k: json.loads(w) for k, w in episodes.values() if w is not None}
    return _steps_frame(store, {e: k for e, (k, _) in episodes.items()}), world


def _steps_frame(store, keys: dict[int, str]):
    import pandas as pd

    df = store.reader("step", contents=list(STEP_ENTITIES)).to_pandas()
    out = pd.DataFrame(
        {
            "step": df["step"].to_numpy(np.int64),
            "episode": df["episode"].to_numpy(np.int64),
            "episode_step": df["episode_step"].to_numpy(np.int64),
        }
    )
    for entity, names in SERIES:
        name = f"{entity}:Scalars:scalars"
        # An entity missing (older recordings have no /pose) or missing at some rows: NaN.
        col = df[name] if name in df.columns else [None] * len(df)
        values = np.full((len(df), len(names)), np.nan)
        for r, v in enumerate(col):
            if not _missing(v):
                values[r] = np.asarray(v, dtype=np.float64)
        for i, name in enumerate(names):
            out[name] = values[:, i]
    for name in ("keys", "human_action", "executed_action", "frame_seq"):
        out[name] = out[name].astype(np.int64)
    out.insert(3, "episode_key", out["episode"].map(keys))
    return out.sort_values("step", kind="stable").reset_index(drop=True)


def _episode_values(store) -> dict[int, tuple[str, str | None]]:
    """{episode ordinal: (episode_key, world JSON or None)} from the ``/episode`` entity."""
    ep = store.reader("episode", contents="/episode").to_pandas()
    worlds = ep["/episode:world"] if "/episode:world" in ep.columns else [None] * len(ep)
    out = {}
    for e, k, w in zip(ep["episode"], ep["/episode:episode_key"], worlds, strict=True):
        out[int(e)] = (str(k[0]), None if _missing(w) else str(w[0]))
    return out


def _missing(v: Any) -> bool:
    # pandas gives None or a float NaN for a row without the component.
    return v is None or (isinstance(v, float) and np.isnan(v))
