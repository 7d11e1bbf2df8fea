"""Everything one participant does, on disk: the event log, rerun recordings, transitions.

Crash safety (nothing completed is lost when the server is killed):

- ``events.jsonl`` is append-only, one fsynced line per event (``storage.EventLog``).
- A streaming ``.rrd`` killed mid-write is unreadable (``RrdReader`` rejects a file cut short),
  so each episode is written as its own complete recording ``rrd/<episode_key>.rrd`` (temp file,
  fsync, read back with rerun's reader, rename) when it ends, **before** its ``episode_end``
  event. ``session.rrd`` is rebuilt atomically from those files (in ``episode_end`` order) on a
  worker thread, when the session asks at the end of each block (``rebuild_session_soon``) and
  when the recorder closes, so it is always either the previous or the new complete recording.
  A rebuild re-reads every episode so far, so its total grows with the square of the session's
  length: recording a 125-episode session took 95 s of CPU with a rebuild after every episode,
  as it once was, and 13 s with one per block, episode files included (``bench --sections
  server``). It runs only between episodes (it gives up when the next episode's first step
  arrives and retries at the next break).
- While an episode runs, its steps also go to ``rrd/<episode_key>.partial.jsonl`` (JSON lines,
  flushed about once a second) so that an episode cut off by a crash still has its steps; at
  the next start (or when the session aborts the episode, or another one starts without this one
  ending) such a file is renamed to ``<episode_key>.aborted.jsonl`` and listed in
  ``Recorder.aborted``.

``log_step`` only appends the record to a deque (2.4 us with the StepRecord built) and wakes
nobody: the worker thread takes the steps in batches, when its next job arrives or every
``_STEP_POLL_S``, and does the JSON journal (about 9 us a step). Woken at every step, each
recorder of a serving process took the GIL 50 times a second, and each such handover can delay
some game loop's step (``bench --sections load``). ``end_episode`` waits for the worker to write
the episode's ``.rrd`` (about 25 ms for 500 steps: the steps are sent as columns, the 2D
geometry is computed there with numpy), then writes the transitions and the event.

Rerun layout (``docs/data-format.md``): entity paths ``/meta`` (static), ``/episode``,
``/obs``, ``/pose``, ``/action``, ``/reward``, ``/emp_bonus``, ``/timing``, and the game in 2D
under ``/world`` (``terrain``, ``pad``, ``flags`` at each episode's first step; ``lander`` and
``legs`` at every step); timelines ``step`` (global step counter over the participant's
episodes), ``episode`` (0-based ordinal of the episode among the participant's completed
episodes), ``episode_step`` (the step within the episode) and ``server_time``.

Full disks: rerun never writes to disk itself. Each recording is encoded in memory (a binary
sink; rerun's file sink on a full disk left a torn file and then blocked in ``flush`` and
``disconnect`` for good) and written by ``writes.atomic_write_bytes``, which checks every step and
reads the file back before it replaces the old one. A refused write raises ``WriteFailed``
(one line): ``end_episode`` raises it and writes no ``episode_end`` (the attempt is replayed
at the next start); a refused ``session.rrd`` rebuild or step journal is kept in ``failure``,
which ``check()`` raises (the session calls it before each episode). Every wait is bounded:
rerun's flushes, the process-wide gate, ``end_episode``, ``flush`` and ``close``.

Threads: rerun never drops a Python-made ``RecordingStream`` on its own (rerun issue #2116: it
is only disconnected and parked, with its batcher and sink threads), and a stream saved with a
``default_blueprint`` keeps its blueprint stream alive through a reference cycle. Both cost two
OS threads per stream, i.e. about 50 per bot participant; ``_sink_with_blueprint`` and
``_release_streams`` give them back after every file (rerun-sdk is pinned for this). The
release flushes every stream of the process and, run while another thread was creating one,
deadlocked (seen with 4 sessions in one process), so every rerun job of every recorder runs
under one process-wide gate (``_GATE``): an episode file waits at most for another's (tens of
ms), and a session.rrd rebuild gives the gate up to any episode file that is waiting.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import io
import json
import logging
import os
import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from study_server.lander.env import H, W
from study_server.lander.geometry import body_outlines, flag_strips, leg_outlines
from study_server.server.protocol import Protocol
from study_server.server.storage import (
    EVENTS,
    EventLog,
    ParticipantRecord,
    dumps,
    inside,
    read_jsonl,
)
from study_server.writes import WriteFailed, atomic_write_bytes, failed, fsync_dir

log = logging.getLogger(__name__)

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
# Colours of the 2D view (those of the page, web/scene.py).
WORLD_STYLE = {
    "/world/terrain": ((215, 215, 215), 0.04),
    "/world/pad": ((230, 171, 2), 0.06),
    "/world/flags": ((230, 171, 2), 0.03),
    "/world/lander": ((128, 102, 230), 0.03),
    "/world/legs": ((110, 90, 205), 0.02),
}
_FLUSH_EVERY_S = 1.0  # how often the partial-episode journal reaches the OS
_STEP_POLL_S = 0.2  # how often the worker takes the steps logged since (well under the flush)
_END_TIMEOUT_S = 60.0  # longest end_episode waits for the episode's .rrd
# Longest a rerun flush (encoding into memory: ~25 ms for 500 steps, ~1 s for a whole session
# on a loaded machine) or a wait for the process-wide rerun gate may take before it fails.
_RERUN_TIMEOUT_S = 30.0
_CLOSE_TIMEOUT_S = 60.0  # longest flush() and close() wait for the recorder's thread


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


def _f(x: float | None) -> float:
    return float("nan") if x is None else float(x)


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
                row_shares=[2, 1, 1],
            ),
            column_shares=[1, 1],
        ),
        rrb.TimePanel(timeline="step"),
        collapse_panels=False,
    )


def _sink_with_blueprint(stream, application_id: str = APPLICATION_ID):
    """Send ``stream`` to an in-memory rrd with ``blueprint()`` as its default blueprint; returns
    the sink (``_encoded`` reads it). Nothing touches the disk.

    Built as rerun 0.41's ``save`` builds its blueprint (``create_in_memory_blueprint``), plus the
    disconnect that frees the blueprint stream once the sink has taken it (else it references
    itself through its sink and keeps two OS threads for good).
    """
    from rerun import bindings

    bp = _blueprint_stream(application_id)
    storage = bindings.memory_recording(recording=bp.to_native())
    native = stream.to_native()
    sink = bindings.binary_stream(recording=native)
    bindings.send_blueprint(storage, make_active=False, make_default=True, recording=native)
    bp.disconnect()
    return sink


def _blueprint_stream(application_id: str):
    import rerun as rr
    from rerun import bindings

    bp = rr.RecordingStream._from_native(
        bindings.new_blueprint(
            application_id=application_id,
            make_default=False,
            make_thread_default=False,
            default_enabled=True,
        )
    )
    bp.set_time("blueprint", sequence=0)
    blueprint()._log_to_stream(bp)
    return bp


def _encoded(stream, sink) -> bytes:
    """The complete rrd (footer included) of ``stream``, which is then closed; bounded waits."""
    stream.flush(timeout_sec=_RERUN_TIMEOUT_S)
    stream.disconnect()
    return sink.read(flush=True, flush_timeout_sec=_RERUN_TIMEOUT_S) or b""


def check_rrd(path: Path) -> None:
    """Raise unless ``path`` reads back with rerun's reader as a whole recording (its footer, which
    rerun writes last, is there; a file cut short has none)."""
    import rerun as rr

    reader = rr.chunk.RrdReader(path)  # a torn frame raises here
    reader.store()  # raises without the footer (no warnings filter: that would be process-wide)
    if not reader.recordings():
        raise ValueError("no recording in it")


def _check_npz(path: Path) -> None:
    with np.load(path, allow_pickle=False) as z:
        for name in z.files:
            z[name]


def _release_streams() -> None:
    """Free the threads of every RecordingStream nothing references any more (see module doc).

    This is what ``rr.init`` does first. It flushes every stream of the process, so call it only
    holding ``_GATE``, after the job's own streams went out of scope.
    """
    from rerun import bindings

    bindings.flush_and_cleanup_orphaned_recordings()


class _Gate:
    """One rerun job at a time in this process; ``urgent`` waiters can make a rebuild yield."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._urgent = 0  # threads waiting with urgent=True (episode files, warm-up)
        self._count = threading.Lock()

    @contextlib.contextmanager
    def held(self, urgent: bool):
        if urgent:
            with self._count:
                self._urgent += 1
        try:
            got = self._lock.acquire(timeout=_RERUN_TIMEOUT_S)
        finally:
            if urgent:
                with self._count:
                    self._urgent -= 1
        if not got:
            raise TimeoutError(f"another recording held rerun for {_RERUN_TIMEOUT_S:.0f} s")
        try:
            yield
        finally:
            self._lock.release()

    def urgent_waiting(self) -> bool:
        return self._urgent > 0


_GATE = _Gate()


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
        # Steps wait here, in order, until the worker takes them (before any later job: each
        # job's put happens after the steps logged before it were appended).
        self._steps: collections.deque[tuple[str, StepRecord]] = collections.deque()
        # The first write the worker thread could not do (a session.rrd rebuild, a step journal):
        # ``check()`` raises it. end_episode raises its own failures at once.
        self.failure: WriteFailed | None = None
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
        self._steps.append((episode_key, step))  # atomic; no wake-up (see the module docstring)

    def end_episode(
        self,
        episode_key: str,
        summary: dict,
        transitions: dict[str, np.ndarray],
        world: dict | None = None,
    ) -> dict:
        """Finish an episode: its .rrd, then ``transitions/<key>.npz``, then the episode_end event.

        ``world``: the episode's static scene, ``{"terrain": [[x, y], ...], "flag_x": [x1, x2],
        "pad_y": y, "pad_chunk": c, "start_pose": [9 floats]}`` (metres; ``start_pose`` as
        ``POSE_NAMES``, before the first step), recorded in the .rrd (``/episode``'s ``world``
        and ``/world/*``).
        Each file is complete on disk before the event that points at it is written, so an
        ``episode_end`` in the log always means its data is there. Returns the event.
        """
        done: Future = Future()
        self._q.put(("end", episode_key, summary, world, done))
        extra: dict[str, Any] = {"episode_key": episode_key}
        try:
            extra.update(done.result(timeout=_END_TIMEOUT_S))  # bounded: rerun can get stuck
        except WriteFailed:
            raise  # the disk refused it: no episode_end; the attempt is replayed next start
        except TimeoutError as e:
            raise failed(f"rrd/{episode_key}.rrd", TimeoutError("no answer from rerun")) from e
        except Exception as e:  # keep the event and the transitions even if the rrd failed
            log.exception("rrd of episode %s failed", episode_key)
            extra["rrd_error"] = repr(e)
        if transitions:
            buf = io.BytesIO()
            np.savez(buf, **{k: np.asarray(v) for k, v in transitions.items()})
            rel = f"transitions/{episode_key}.npz"
            atomic_write_bytes(inside(self.pdir, rel), buf.getvalue(), check=_check_npz)
            extra["transitions"] = rel
        event = self.event("episode_end", **summary, **extra)
        if "rrd" in extra:  # in session.rrd from its next rebuild (never an unended one)
            self._q.put(("commit", extra["rrd"], extra["global_step0"] + extra["steps_logged"]))
        return event

    def rebuild_session_soon(self) -> None:
        """Rebuild ``session.rrd`` from every episode ended so far, when the worker is next idle
        (between episodes: it gives up when a step arrives and tries again at the next break).
        The session asks at the end of each block; ``close`` always rebuilds."""
        self._q.put(("rebuild",))

    def abort_episode(self, episode_key: str) -> None:
        """The episode will never end (the session aborted it): its steps go aside now, to
        ``rrd/<episode_key>.aborted.jsonl`` (kept for audit, never part of ``session.rrd``)."""
        self._q.put(("abort", episode_key))

    def check(self) -> None:
        """Raise the ``WriteFailed`` of a write the worker thread could not do, if any."""
        if self.failure is not None:
            raise self.failure

    def flush(self) -> None:
        """Wait until everything queued so far (including a session.rrd rebuild) is on disk
        (``TimeoutError`` after ``_CLOSE_TIMEOUT_S``)."""
        done: Future = Future()
        self._q.put(("barrier", done))
        done.result(timeout=_CLOSE_TIMEOUT_S)

    def close(self) -> None:
        """Finish pending writes, rebuild session.rrd if needed, close the log."""
        if self._closed:
            return
        self._closed = True
        self._q.put(("rebuild",))
        self._q.put(("stop",))
        self._worker.join(_CLOSE_TIMEOUT_S)
        if self._worker.is_alive():  # a stuck rerun: the daemon thread is left, the log closed
            log.error("recorder %s: still writing after %.0f s", self.record.id, _CLOSE_TIMEOUT_S)
        self._events.close()

    def _fail(self, e: WriteFailed) -> None:
        log.error("recorder %s: %s", self.record.id, e)
        if self.failure is None:
            self.failure = e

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
                item = self._q.get(timeout=_STEP_POLL_S)
            except queue.Empty:
                item = None
            self._take_steps(buffers, journals)
            try:
                stop = self._handle(item, buffers, journals)
            except Exception as e:  # never die: end_episode and flush wait on this thread
                log.exception("recorder %s: %r failed", self.record.id, item and item[0])
                fut = item[-1] if item else None
                if isinstance(fut, Future) and not fut.done():
                    fut.set_exception(e)
                stop = bool(item and item[0] == "stop")
            if stop:
                return
            now = time.monotonic()
            if now - last_flush >= _FLUSH_EVERY_S:
                self._flush_journals(journals)
                last_flush = now
            # Rebuild only between episodes: it is the slowest job (up to ~1 s for a whole
            # session on a loaded machine) and, run during play, it delays game-loop steps.
            if self._rebuild_pending and not buffers and not self._steps and self._q.empty():
                self._rebuild_pending = not self._rebuild_session(abortable=True)

    def _take_steps(self, buffers: dict[str, list[StepRecord]], journals: dict) -> None:
        """The steps logged since the last time, in order, each on its own (one that fails is
        logged and the others still go in)."""
        while self._steps:
            key, step = self._steps.popleft()
            try:
                self._add_step(key, step, buffers, journals)
            except Exception:
                log.exception("recorder %s: a step failed", self.record.id)

    def _add_step(self, key: str, step: StepRecord, buffers: dict, journals: dict) -> None:
        if key not in buffers:
            # One episode at a time: steps of a new key mean an earlier unfinished episode
            # was abandoned (e.g. aborted by the session); keep its steps aside.
            for old in list(buffers):
                self._set_aside(old, buffers, journals)
            buffers[key] = []
            path = inside(self.rrd_dir, f"{key}.partial.jsonl")
            try:
                journals[key] = open(path, "a")  # noqa: SIM115 (open for the episode)
            except OSError as e:
                self._fail(failed(path, e))
        buffers[key].append(step)
        if key in journals:
            try:
                journals[key].write(dumps(_step_json(step)) + "\n")
            except OSError as e:
                self._drop_journal(key, journals, e)

    def _handle(self, item, buffers: dict[str, list[StepRecord]], journals: dict) -> bool:
        """Do one queued job; True when the worker should stop."""
        kind = item[0] if item else None
        if kind == "end":
            _, key, summary, world, done = item
            steps = buffers.pop(key, [])
            try:
                done.set_result(self._write_episode(key, steps, summary, world))
            except Exception as e:
                done.set_exception(e)
            f = journals.pop(key, None)
            if f is not None:
                with contextlib.suppress(OSError):  # its last lines may not fit any more
                    f.close()
            # The .rrd (or the error) is recorded; transitions are written next by the caller.
            # Keep the journal if the rrd failed: it is then the only step copy.
            if done.exception() is None:
                (self.rrd_dir / f"{key}.partial.jsonl").unlink(missing_ok=True)
        elif kind == "commit":
            self._episodes.append(item[1])
            self._next_step = item[2]
        elif kind == "abort":
            self._set_aside(item[1], buffers, journals)
        elif kind == "rebuild":
            self._rebuild_pending = True
        elif kind in ("barrier", "stop"):
            self._flush_journals(journals)
            if self._rebuild_pending:
                self._rebuild_session()
                self._rebuild_pending = False
            if kind == "barrier":
                item[1].set_result(None)
            else:
                for f in journals.values():
                    with contextlib.suppress(OSError):
                        f.close()
                return True
        return False

    def _flush_journals(self, journals: dict) -> None:
        for key, f in list(journals.items()):
            try:
                f.flush()
            except OSError as e:
                self._drop_journal(key, journals, e)

    def _drop_journal(self, key: str, journals: dict, e: OSError) -> None:
        """The disk refused the journal: the steps stay in memory (for the .rrd); the failure
        stops the session at its next check."""
        f = journals.pop(key)
        self._fail(failed(inside(self.rrd_dir, f"{key}.partial.jsonl"), e))
        with contextlib.suppress(OSError):
            f.close()

    def _set_aside(self, key: str, buffers: dict, journals: dict) -> None:
        buffers.pop(key, None)
        f = journals.pop(key, None)
        if f is not None:
            with contextlib.suppress(OSError):
                f.close()
            os.replace(self.rrd_dir / f"{key}.partial.jsonl", self.rrd_dir / f"{key}.aborted.jsonl")
            self.aborted.append(key)

    def _stream(self):
        """(stream, its in-memory sink) of a new recording of this participant, /meta logged."""
        import rerun as rr

        s = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=self.record.id)
        sink = _sink_with_blueprint(s)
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
        for entity, names in SERIES:
            s.log(entity, rr.SeriesLines(names=list(names)), static=True)
        # World metres, y up; rerun's 2D views draw y down, so the view (origin "/") flips it.
        s.log(
            "/world", rr.Transform3D(translation=[0.0, H, 0.0], scale=[1.0, -1.0, 1.0]), static=True
        )
        for entity, (colour, radius) in WORLD_STYLE.items():
            s.log(entity, rr.LineStrips2D.from_fields(colors=[colour], radii=[radius]), static=True)
        return s, sink

    def _write_episode(
        self, key: str, steps: list[StepRecord], summary: dict, world: dict | None = None
    ) -> dict:
        try:
            with _GATE.held(urgent=True):
                try:
                    return self._write_episode_file(key, steps, summary, world)
                finally:
                    _release_streams()  # the file's stream went out of scope with the call
        except TimeoutError as e:  # rerun stuck: as good as a refused write
            raise failed(f"rrd/{key}.rrd", e) from e

    def _write_episode_file(
        self, key: str, steps: list[StepRecord], summary: dict, world: dict | None
    ) -> dict:
        import rerun as rr

        rel = f"rrd/{key}.rrd"
        final = inside(self.pdir, rel)
        n = len(steps)
        ordinal = len(self._episodes)
        step0 = self._next_step
        s, sink = self._stream()
        gsteps = np.arange(step0, step0 + n, dtype=np.int64)
        first = [rr.TimeColumn("step", sequence=gsteps[:1] if n else [step0])]
        first.append(rr.TimeColumn("episode", sequence=[ordinal]))
        values = {
            "episode_key": [key],
            "summary": [dumps({k: v for k, v in summary.items() if _is_plain(v)})],
        }
        if world is not None:
            values["world"] = [dumps(world)]
            self._send_scene(s, first, world)
        s.send_columns("/episode", indexes=first, columns=rr.AnyValues.columns(**values))
        if n:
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
            cols = {
                "/obs": obs,
                "/pose": pose,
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
            known = np.flatnonzero(~np.isnan(pose).any(axis=1))
            if known.size:  # the bodies for the 2D view, at the steps whose pose was recorded
                m = int(known.size)
                # One (strips, points, 2) array each: 40 times faster in rerun than a list.
                bodies = body_outlines(pose[known])
                legs = leg_outlines(pose[known]).reshape(2 * m, -1, 2)
                for entity, strips, per_step in (
                    ("/world/lander", bodies, 1),
                    ("/world/legs", legs, 2),
                ):
                    lengths = np.full(m, per_step, dtype=np.int32)
                    s.send_columns(
                        entity,
                        indexes=at(known),
                        columns=rr.LineStrips2D.columns(strips=strips).partition(lengths),
                    )
        data = _encoded(s, sink)
        atomic_write_bytes(final, data, check=check_rrd)
        return {
            "rrd": rel,
            "rrd_sha256": hashlib.sha256(data).hexdigest(),
            "global_step0": step0,
            "steps_logged": n,
            "episode_ordinal": ordinal,
        }

    @staticmethod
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

    def _rebuild_session(self, abortable: bool = False) -> bool:
        """session.rrd = every completed episode's .rrd merged, written atomically.

        ``abortable``: give up (returning False, to retry later) as soon as anything is queued,
        e.g. the first step of the next episode, so that the rebuild never competes with play,
        or as soon as another recorder waits to write an episode file.
        """
        if not self._episodes or self._built == len(self._episodes):
            return True
        try:
            with _GATE.held(urgent=False):
                try:
                    return self._rebuild_file(abortable)
                finally:
                    _release_streams()
        except TimeoutError as e:
            self._fail(failed(self.pdir / "session.rrd", e))
            return True

    def _rebuild_file(self, abortable: bool) -> bool:
        import rerun as rr

        t0 = time.perf_counter()
        final = self.pdir / "session.rrd"
        episodes = list(self._episodes)
        try:
            s = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=self.record.id)
            sink = _sink_with_blueprint(s)
            for rel in episodes:
                if abortable and (self._steps or not self._q.empty() or _GATE.urgent_waiting()):
                    s.disconnect()
                    return False
                s.send_chunks(rr.chunk.RrdReader(inside(self.pdir, rel)).stream())
            atomic_write_bytes(final, _encoded(s, sink), check=check_rrd)
            self._built = len(episodes)
        except WriteFailed as e:  # the previous session.rrd is intact
            self._fail(e)
            return True
        except Exception:
            log.exception("rebuilding %s failed (the per-episode files are intact)", final)
            return True  # do not retry in a loop; close() tries once more
        log.debug(
            "rebuilt %s from %d episodes in %.3f s",
            final,
            len(episodes),
            time.perf_counter() - t0,
        )
        return True


def _warm_up_rerun() -> None:
    # The first recording with a blueprint in a process costs ~0.4 s; pay it here, not in
    # end_episode.
    try:
        with _GATE.held(urgent=True):
            try:
                _warm_up_once()
            finally:
                _release_streams()
    except Exception:  # pragma: no cover - the real write will report the problem
        log.exception("rerun warm-up failed")


def _warm_up_once() -> None:
    import rerun as rr

    app = APPLICATION_ID + "-warmup"
    s = rr.RecordingStream(application_id=app)
    _encoded(s, _sink_with_blueprint(s, app))  # the blueprint is the slow part


def _is_plain(v: Any) -> bool:
    return isinstance(v, (str, int, float, bool, type(None), list, dict, np.generic))


def _step_json(st: StepRecord) -> dict:
    # Field by field, not dataclasses.asdict: its recursive deep copy was most of the worker's
    # per-step time, and that time holds the GIL the game loop needs.
    d = {name: getattr(st, name) for name in _STEP_FIELDS}
    d["obs"] = np.asarray(st.obs, dtype=np.float64).tolist()
    return d


_STEP_FIELDS = tuple(f.name for f in fields(StepRecord))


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
