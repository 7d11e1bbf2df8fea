"""Everything one participant does, on disk: the event log, rerun recordings, transitions.

Crash safety (nothing completed is lost when the server is killed):

- ``events.jsonl`` is append-only, one fsynced line per event (``storage.EventLog``).
- A streaming ``.rrd`` killed mid-write is unreadable (``RrdReader`` rejects a file cut short),
  so each episode is written as its own complete recording ``rrd/<episode_key>.rrd`` (temp file,
  fsync, rename) when it ends, **before** its ``episode_end`` event. ``session.rrd`` is rebuilt
  atomically from those files (in ``episode_end`` order) on a worker thread between episodes
  (it gives up when the next episode's first step arrives and retries at the next break), so it
  is always either the previous or the new complete recording.
- While an episode runs, its steps also go to ``rrd/<episode_key>.partial.jsonl`` (JSON lines,
  flushed about once a second) so that an episode cut off by a crash still has its steps; at
  the next start (or when another episode starts without this one ending) such a file is renamed
  to ``<episode_key>.aborted.jsonl`` and listed in ``Recorder.aborted``.

``log_step`` only puts the record on a queue (about a microsecond); the worker thread does the
JSON journal. ``end_episode`` waits for the worker to write the episode's ``.rrd`` (about 15 ms for
500 steps: the steps are sent as columns), then writes the transitions and the event.

Rerun layout (``docs/data-format.md``): entity paths ``/meta`` (static), ``/episode``,
``/obs``, ``/action``, ``/reward``, ``/emp_bonus``, ``/timing``; timelines ``step`` (global step
counter over the participant's episodes), ``episode`` (0-based ordinal of the episode among the
participant's completed episodes), ``episode_step`` (the step within the episode) and
``server_time``.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import logging
import os
import queue
import tempfile
import threading
import time
from concurrent.futures import Future
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from study_server.server.protocol import Protocol
from study_server.server.storage import (
    EVENTS,
    EventLog,
    ParticipantRecord,
    atomic_write_bytes,
    dumps,
    fsync_dir,
    read_jsonl,
)

log = logging.getLogger(__name__)

APPLICATION_ID = "study-server"
OBS_NAMES = ("x", "y", "vx", "vy", "angle", "angular_velocity", "leg_left", "leg_right", "pad_x")
ACTION_NAMES = ("keys", "human_action", "copilot_action", "executed_action")
REWARD_NAMES = ("reward", "copilot_reward")
TIMING_NAMES = ("frame_seq", "client_ms", "server_t")
STEP_ENTITIES = ("/obs", "/action", "/reward", "/emp_bonus", "/timing")
_FLUSH_EVERY_S = 1.0  # how often the partial-episode journal reaches the OS
_END_TIMEOUT_S = 60.0  # longest end_episode waits for the episode's .rrd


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


def _f(x: float | None) -> float:
    return float("nan") if x is None else float(x)


def blueprint():
    """The default view: observation, actions, rewards and empowerment bonus over time."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/obs", name="observation"),
            rrb.TimeSeriesView(origin="/action", name="actions"),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="/reward", name="reward"),
                rrb.TimeSeriesView(origin="/emp_bonus", name="empowerment bonus"),
            ),
            row_shares=[2, 1, 1],
        ),
        rrb.TimePanel(timeline="step"),
        collapse_panels=False,
    )


class Recorder:
    """Writes one participant's data under ``pdir``; safe to use from several threads."""

    def __init__(self, pdir: str | Path, record: ParticipantRecord, protocol: Protocol):
        self.pdir = Path(pdir)
        self.record = record
        self.protocol = protocol
        self.rrd_dir = self.pdir / "rrd"
        self.transitions_dir = self.pdir / "transitions"
        for d in (self.rrd_dir, self.transitions_dir):
            d.mkdir(parents=True, exist_ok=True)
        self._events = EventLog(self.pdir / EVENTS)
        past, _ = read_jsonl(self.pdir / EVENTS)
        ends = [e for e in past if e.get("type") == "episode_end" and e.get("rrd")]
        # Completed episodes in order; session.rrd is always rebuilt from exactly these.
        self._episodes: list[str] = [e["rrd"] for e in ends]
        self._next_step = max(
            (int(e.get("global_step0", 0)) + int(e.get("steps_logged", 0)) for e in ends),
            default=0,
        )
        # How many episodes the session.rrd on disk holds (unknown after a restart: rebuild).
        self._built = -1
        self.aborted: list[str] = self._rename_partials()
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self._rebuild_pending = False
        self._worker = threading.Thread(target=self._run, name=f"recorder-{record.id}", daemon=True)
        self._worker.start()
        if self._episodes:
            self._q.put(("rebuild",))

    # ------------------------------------------------------------ caller side

    def event(self, type: str, **fields: Any) -> dict:
        """Append one event to events.jsonl (fsynced before returning) and return it."""
        return self._events.append(type, **fields)

    def log_step(self, episode_key: str, step: StepRecord) -> None:
        """Queue one step (cheap enough for the 50 Hz game loop; the worker does the I/O)."""
        self._q.put(("step", episode_key, step))

    def end_episode(
        self, episode_key: str, summary: dict, transitions: dict[str, np.ndarray]
    ) -> dict:
        """Finish an episode: its .rrd, then ``transitions/<key>.npz``, then the episode_end event.

        Each file is complete on disk before the event that points at it is written, so an
        ``episode_end`` in the log always means its data is there. Returns the event.
        """
        done: Future = Future()
        self._q.put(("end", episode_key, summary, done))
        extra: dict[str, Any] = {"episode_key": episode_key}
        try:
            # Bounded: a stuck rerun write must not freeze the session; the event still lands.
            extra.update(done.result(timeout=_END_TIMEOUT_S))
        except Exception as e:  # keep the event and the transitions even if the rrd failed
            log.exception("rrd of episode %s failed", episode_key)
            extra["rrd_error"] = repr(e)
        if transitions:
            buf = io.BytesIO()
            np.savez(buf, **{k: np.asarray(v) for k, v in transitions.items()})
            rel = f"transitions/{episode_key}.npz"
            atomic_write_bytes(self.pdir / rel, buf.getvalue())
            extra["transitions"] = rel
        event = self.event("episode_end", **summary, **extra)
        if "rrd" in extra:
            self._q.put(("rebuild",))
        return event

    def flush(self) -> None:
        """Wait until everything queued so far (including a session.rrd rebuild) is on disk."""
        done: Future = Future()
        self._q.put(("barrier", done))
        done.result()

    def close(self) -> None:
        """Finish pending writes, rebuild session.rrd if needed, close the log."""
        if self._closed:
            return
        self._closed = True
        self._q.put(("rebuild",))
        self._q.put(("stop",))
        self._worker.join()
        self._events.close()

    # ------------------------------------------------------------ worker side

    def _rename_partials(self) -> list[str]:
        keys = []
        for p in sorted(self.rrd_dir.glob("*.partial.jsonl")):
            key = p.name.removesuffix(".partial.jsonl")
            os.replace(p, self.rrd_dir / f"{key}.aborted.jsonl")
            keys.append(key)
        for d in (self.pdir, self.rrd_dir, self.transitions_dir):
            for p in d.glob(".*.tmp"):  # a half-written temp file is never data
                p.unlink(missing_ok=True)
        if keys:
            fsync_dir(self.rrd_dir)
        return keys

    def _run(self) -> None:
        buffers: dict[str, list[StepRecord]] = {}
        journals: dict[str, Any] = {}
        last_flush = time.monotonic()
        _warm_up_rerun()
        while True:
            try:
                item = self._q.get(timeout=_FLUSH_EVERY_S)
            except queue.Empty:
                item = None
            try:
                if self._handle(item, buffers, journals):
                    return
            except Exception as e:  # never die: end_episode and flush wait on this thread
                log.exception("recorder %s: %r failed", self.record.id, item and item[0])
                fut = item[-1] if item else None
                if isinstance(fut, Future) and not fut.done():
                    fut.set_exception(e)
                if item and item[0] == "stop":
                    return
            now = time.monotonic()
            if now - last_flush >= _FLUSH_EVERY_S:
                for f in journals.values():
                    f.flush()
                last_flush = now
            # Rebuild only between episodes: it is the slowest job (up to ~1 s for a whole
            # session on a loaded machine) and, run during play, it delays game-loop steps.
            if self._rebuild_pending and not buffers and self._q.empty():
                self._rebuild_pending = not self._rebuild_session(abortable=True)

    def _handle(self, item, buffers: dict[str, list[StepRecord]], journals: dict) -> bool:
        """Do one queued job; True when the worker should stop."""
        kind = item[0] if item else None
        if kind == "step":
            _, key, step = item
            if key not in buffers:
                # One episode at a time: steps of a new key mean an earlier unfinished episode
                # was abandoned (e.g. aborted by the session); keep its steps aside.
                for old in list(buffers):
                    self._set_aside(old, buffers, journals)
                buffers[key] = []
                journals[key] = open(self.rrd_dir / f"{key}.partial.jsonl", "a")
            buffers[key].append(step)
            journals[key].write(dumps(_step_json(step)) + "\n")
        elif kind == "end":
            _, key, summary, done = item
            steps = buffers.pop(key, [])
            try:
                done.set_result(self._write_episode(key, steps, summary))
            except Exception as e:
                done.set_exception(e)
            f = journals.pop(key, None)
            if f is not None:
                f.close()
                # The .rrd (or the error) is recorded; transitions are written next by the
                # caller. Keep the journal if the rrd failed: it is then the only step copy.
                if done.exception() is None:
                    (self.rrd_dir / f"{key}.partial.jsonl").unlink(missing_ok=True)
        elif kind == "rebuild":
            self._rebuild_pending = True
        elif kind in ("barrier", "stop"):
            for f in journals.values():
                f.flush()
            if self._rebuild_pending:
                self._rebuild_session()
                self._rebuild_pending = False
            if kind == "barrier":
                item[1].set_result(None)
            else:
                for f in journals.values():
                    f.close()
                return True
        return False

    def _set_aside(self, key: str, buffers: dict, journals: dict) -> None:
        buffers.pop(key, None)
        f = journals.pop(key, None)
        if f is not None:
            f.close()
            os.replace(self.rrd_dir / f"{key}.partial.jsonl", self.rrd_dir / f"{key}.aborted.jsonl")
            self.aborted.append(key)

    def _stream(self, path: Path):
        import rerun as rr

        s = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=self.record.id)
        s.save(path, default_blueprint=blueprint())
        r, p = self.record, self.protocol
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
        for entity, names in (
            ("/obs", OBS_NAMES),
            ("/action", ACTION_NAMES),
            ("/reward", REWARD_NAMES),
            ("/emp_bonus", ("emp_bonus",)),
            ("/timing", TIMING_NAMES),
        ):
            s.log(entity, rr.SeriesLines(names=list(names)), static=True)
        return s

    def _write_episode(self, key: str, steps: list[StepRecord], summary: dict) -> dict:
        import rerun as rr

        rel = f"rrd/{key}.rrd"
        final = self.pdir / rel
        tmp = self.rrd_dir / f".{key}.rrd.tmp"
        n = len(steps)
        ordinal = len(self._episodes)
        step0 = self._next_step
        s = self._stream(tmp)
        gsteps = np.arange(step0, step0 + n, dtype=np.int64)
        index = [rr.TimeColumn("step", sequence=gsteps)]
        first = [rr.TimeColumn("step", sequence=gsteps[:1] if n else [step0])]
        first.append(rr.TimeColumn("episode", sequence=[ordinal]))
        s.send_columns(
            "/episode",
            indexes=first,
            columns=rr.AnyValues.columns(
                episode_key=[key],
                summary=[dumps({k: v for k, v in summary.items() if _is_plain(v)})],
            ),
        )
        if n:
            index += [
                rr.TimeColumn("episode", sequence=np.full(n, ordinal, dtype=np.int64)),
                rr.TimeColumn("episode_step", sequence=[st.step for st in steps]),
                rr.TimeColumn("server_time", timestamp=[st.server_t for st in steps]),
            ]
            obs = np.stack([np.asarray(st.obs, dtype=np.float64).reshape(-1) for st in steps])
            cols = {
                "/obs": obs,
                "/action": np.array(
                    [
                        (st.keys, st.human_action, _f(st.copilot_action), st.executed_action)
                        for st in steps
                    ],
                    dtype=np.float64,
                ),
                "/reward": np.array(
                    [(st.reward, _f(st.copilot_reward)) for st in steps], dtype=np.float64
                ),
                "/emp_bonus": np.array([[_f(st.emp_bonus)] for st in steps], dtype=np.float64),
                "/timing": np.array(
                    [(st.frame_seq, st.client_ms, st.server_t) for st in steps], dtype=np.float64
                ),
            }
            for entity, arr in cols.items():
                width = arr.shape[1]
                s.send_columns(
                    entity,
                    indexes=index,
                    columns=rr.Scalars.columns(scalars=arr.reshape(-1)).partition([width] * n),
                )
        s.flush()
        s.disconnect()  # writes the footer and closes the file
        with open(tmp, "rb") as f:
            data = f.read()
            os.fsync(f.fileno())
        os.replace(tmp, final)
        fsync_dir(self.rrd_dir)
        self._episodes.append(rel)
        self._next_step = step0 + n
        return {
            "rrd": rel,
            "rrd_sha256": hashlib.sha256(data).hexdigest(),
            "global_step0": step0,
            "steps_logged": n,
            "episode_ordinal": ordinal,
        }

    def _rebuild_session(self, abortable: bool = False) -> bool:
        """session.rrd = every completed episode's .rrd merged, written atomically.

        ``abortable``: give up (returning False, to retry later) as soon as anything is queued,
        e.g. the first step of the next episode, so that the rebuild never competes with play.
        """
        import rerun as rr

        if not self._episodes or self._built == len(self._episodes):
            return True
        t0 = time.perf_counter()
        final = self.pdir / "session.rrd"
        tmp = self.pdir / ".session.rrd.tmp"
        try:
            s = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=self.record.id)
            s.save(tmp, default_blueprint=blueprint())
            for rel in self._episodes:
                if abortable and not self._q.empty():
                    s.disconnect()
                    tmp.unlink(missing_ok=True)
                    return False
                s.send_chunks(rr.chunk.RrdReader(self.pdir / rel).stream())
            s.flush()
            s.disconnect()
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
            os.replace(tmp, final)
            fsync_dir(self.pdir)
            self._built = len(self._episodes)
        except Exception:
            log.exception("rebuilding %s failed (the per-episode files are intact)", final)
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            return True  # do not retry in a loop; close() tries once more
        log.debug(
            "rebuilt %s from %d episodes in %.3f s",
            final,
            len(self._episodes),
            time.perf_counter() - t0,
        )
        return True


def _warm_up_rerun() -> None:
    # The first RecordingStream.save in a process costs ~0.4 s; pay it here, not in end_episode.
    try:
        import rerun as rr

        with tempfile.TemporaryDirectory(prefix="rr-warmup-") as d:
            s = rr.RecordingStream(application_id=APPLICATION_ID + "-warmup")
            s.save(Path(d) / "warmup.rrd", default_blueprint=blueprint())  # the slow part
            s.flush()
            s.disconnect()
    except Exception:  # pragma: no cover - the real write will report the problem
        log.exception("rerun warm-up failed")


def _is_plain(v: Any) -> bool:
    return isinstance(v, (str, int, float, bool, type(None), list, dict, np.generic))


def _step_json(st: StepRecord) -> dict:
    d = asdict(st)
    d["obs"] = np.asarray(st.obs, dtype=np.float64).tolist()
    return d


def read_events(pdir: str | Path) -> list[dict]:
    """Every event of ``pdir/events.jsonl``; a torn last line is ignored and logged as a warning.

    Use ``read_events_checked`` to also get the warnings.
    """
    return read_jsonl(Path(pdir) / EVENTS)[0]


def read_events_checked(pdir: str | Path) -> tuple[list[dict], list[str]]:
    """(events, warnings): the warnings name the torn or malformed lines that were skipped."""
    return read_jsonl(Path(pdir) / EVENTS)


def read_rrd_steps(path: str | Path):
    """Per-step rows of a recording (a ``session.rrd`` or one ``rrd/<key>.rrd``), as pandas.

    Columns: ``step``, ``episode``, ``episode_step``, ``episode_key``, one column per
    observation dimension (``x`` ... ``pad_x``), ``keys``, ``human_action``, ``copilot_action``,
    ``executed_action``, ``reward``, ``copilot_reward``, ``emp_bonus``, ``frame_seq``,
    ``client_ms``, ``server_t``. Rows are sorted by ``step``; missing values are NaN.
    """
    import pandas as pd
    import rerun as rr

    store = rr.chunk.RrdReader(path).stream().collect()
    df = store.reader("step", contents=list(STEP_ENTITIES)).to_pandas()
    out = pd.DataFrame(
        {
            "step": df["step"].to_numpy(np.int64),
            "episode": df["episode"].to_numpy(np.int64),
            "episode_step": df["episode_step"].to_numpy(np.int64),
        }
    )
    for entity, names in (
        ("/obs", OBS_NAMES),
        ("/action", ACTION_NAMES),
        ("/reward", REWARD_NAMES),
        ("/emp_bonus", ("emp_bonus",)),
        ("/timing", TIMING_NAMES),
    ):
        col = df[f"{entity}:Scalars:scalars"]
        values = np.stack([np.asarray(v, dtype=np.float64) for v in col])
        for i, name in enumerate(names):
            out[name] = values[:, i]
    for name in ("keys", "human_action", "executed_action", "frame_seq"):
        out[name] = out[name].astype(np.int64)
    ep = store.reader("episode", contents="/episode").to_pandas()
    keys = {
        int(e): str(k[0]) for e, k in zip(ep["episode"], ep["/episode:episode_key"], strict=True)
    }
    out.insert(3, "episode_key", out["episode"].map(keys))
    return out.sort_values("step", kind="stable").reset_index(drop=True)
