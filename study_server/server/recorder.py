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
- While an episode runs, its steps also go to ``rrd/<episode_key>.partial.jsonl`` so that an
  episode cut off by a crash still has its steps (``step_journal.py``); an episode that will
  never end has its journal renamed ``<episode_key>.aborted.jsonl``, listed in
  ``Recorder.aborted``.

``log_step`` only appends the record to a deque (2.4 us with the StepRecord built) and wakes
nobody: the worker thread takes the steps in batches, when its next job arrives or every
``_STEP_POLL_S``, and does the JSON journal (about 9 us a step). Woken at every step, each
recorder of a serving process took the GIL 50 times a second, and each such handover can delay
some game loop's step (``bench --sections load``). ``end_episode`` waits for the worker to write
the episode's ``.rrd`` (about 25 ms for 500 steps: the steps are sent as columns, the 2D
geometry is computed there with numpy), then writes the transitions and the event.

The recordings' layout and their readers: ``rrd_format.py``.

Full disks: each recording is encoded in memory and written by ``writes.atomic_write_bytes``,
which checks every step and reads the file back before it replaces the old one. A refused write
raises ``WriteFailed`` (one line): ``end_episode`` raises it and writes no ``episode_end`` (the
attempt is replayed at the next start); a refused ``session.rrd`` rebuild or step journal is kept
in ``failure``, which ``check()`` raises (the session calls it before each episode). Every wait
is bounded: rerun's flushes, the process-wide gate, ``end_episode``, ``flush`` and ``close``.
How rerun is kept from writing to disk, from keeping two threads per recording and from
deadlocking across recorders (every rerun job of every recorder runs under one process-wide
gate): ``rerun_internals.py``, beside the pinned version it is written for.

The worker thread's jobs are named records (``_End``, ``_Commit``, ``_Abort``, ``_Rebuild``,
``_Barrier``, ``_Stop``), queued in the order the callers ask for them.
"""

from __future__ import annotations

import collections
import hashlib
import io
import logging
import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from study_server.event_log import Kind
from study_server.server import rerun_internals, rrd_format
from study_server.server.participant_folder import inside
from study_server.server.protocol import Protocol
from study_server.server.rerun_internals import GATE
from study_server.server.rrd_format import (
    APPLICATION_ID,
    OBS_NAMES,
    POSE_NAMES,
    StepRecord,
    check_rrd,
    read_rrd,
    read_rrd_steps,
    read_rrd_world,
)
from study_server.server.step_journal import StepJournal, set_aside_partials
from study_server.server.storage import EVENTS, EventLog, ParticipantRecord, read_jsonl
from study_server.writes import WriteFailed, atomic_write_bytes, failed

log = logging.getLogger(__name__)

__all__ = [  # the format's names, as callers have imported them from here
    "APPLICATION_ID", "OBS_NAMES", "POSE_NAMES", "Recorder", "StepRecord", "check_rrd",
    "read_events", "read_events_checked", "read_rrd", "read_rrd_steps", "read_rrd_world",
]  # fmt: skip

_FLUSH_EVERY_S = 1.0  # how often the partial-episode journal reaches the OS
_STEP_POLL_S = 0.2  # how often the worker takes the steps logged since (well under the flush)
_END_TIMEOUT_S = 60.0  # longest end_episode waits for the episode's .rrd
_CLOSE_TIMEOUT_S = 60.0  # longest flush() and close() wait for the recorder's thread


# ------------------------------------------------------------ the worker's jobs


@dataclass(frozen=True, slots=True)
class _End:
    """Write the episode's .rrd from its steps; ``done`` gets its fields (or the error)."""

    key: str
    summary: dict
    world: dict | None
    done: Future


@dataclass(frozen=True, slots=True)
class _Commit:
    """The episode's episode_end is written: it is in session.rrd from the next rebuild."""

    rrd: str
    next_step: int


@dataclass(frozen=True, slots=True)
class _Abort:
    """The episode will never end: its steps go aside."""

    key: str


@dataclass(frozen=True, slots=True)
class _Rebuild:
    """Rebuild session.rrd when next idle."""


@dataclass(frozen=True, slots=True)
class _Barrier:
    """Everything queued before is on disk (a pending rebuild included) when ``done`` is set."""

    done: Future


@dataclass(frozen=True, slots=True)
class _Stop:
    """Like a barrier, then the worker ends."""


def _check_npz(path: Path) -> None:
    with np.load(path, allow_pickle=False) as z:
        for name in z.files:
            z[name]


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
        ends = [e for e in past if e.get("type") == Kind.EPISODE_END and e.get("rrd")]
        # Completed episodes in order; session.rrd is always rebuilt from exactly these.
        self._episodes: list[str] = [e["rrd"] for e in ends]
        self._next_step = max(
            (int(e.get("global_step0", 0)) + int(e.get("steps_logged", 0)) for e in ends),
            default=0,
        )
        # How many episodes the session.rrd on disk holds (unknown after a restart: rebuild).
        self._built = -1
        self.aborted = set_aside_partials(self.pdir, self.rrd_dir, self.transitions_dir)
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
            self._q.put(_Rebuild())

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
        self._q.put(_End(episode_key, summary, world, done))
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
            self._q.put(_Commit(extra["rrd"], extra["global_step0"] + extra["steps_logged"]))
        return event

    def rebuild_session_soon(self) -> None:
        """Rebuild ``session.rrd`` from every episode ended so far, when the worker is next idle
        (between episodes: it gives up when a step arrives and tries again at the next break).
        The session asks at the end of each block; ``close`` always rebuilds."""
        self._q.put(_Rebuild())

    def abort_episode(self, episode_key: str) -> None:
        """The episode will never end (the session aborted it): its steps go aside now, to
        ``rrd/<episode_key>.aborted.jsonl`` (kept for audit, never part of ``session.rrd``)."""
        self._q.put(_Abort(episode_key))

    def check(self) -> None:
        """Raise the ``WriteFailed`` of a write the worker thread could not do, if any."""
        if self.failure is not None:
            raise self.failure

    def flush(self) -> None:
        """Wait until everything queued so far (including a session.rrd rebuild) is on disk
        (``TimeoutError`` after ``_CLOSE_TIMEOUT_S``)."""
        done: Future = Future()
        self._q.put(_Barrier(done))
        done.result(timeout=_CLOSE_TIMEOUT_S)

    def close(self) -> None:
        """Finish pending writes, rebuild session.rrd if needed, close the log."""
        if self._closed:
            return
        self._closed = True
        self._q.put(_Rebuild())
        self._q.put(_Stop())
        self._worker.join(_CLOSE_TIMEOUT_S)
        if self._worker.is_alive():  # a stuck rerun: the daemon thread is left, the log closed
            log.error("recorder %s: still writing after %.0f s", self.record.id, _CLOSE_TIMEOUT_S)
        self._events.close()

    def _fail(self, e: WriteFailed) -> None:
        """Keep the first failure of the worker's writes, for ``check()``."""
        log.error("recorder %s: %s", self.record.id, e)
        if self.failure is None:
            self.failure = e

    # ------------------------------------------------------------ worker side

    def _run(self) -> None:
        journal = StepJournal(self.rrd_dir, self._fail, self.aborted)
        last_flush = time.monotonic()
        rerun_internals.warm_up()
        while True:
            try:
                item = self._q.get(timeout=_STEP_POLL_S)
            except queue.Empty:
                item = None
            self._take_steps(journal)
            try:
                stop = self._handle(item, journal)
            except Exception as e:  # never die: end_episode and flush wait on this thread
                log.exception("recorder %s: %s failed", self.record.id, type(item).__name__)
                fut = getattr(item, "done", None)
                if isinstance(fut, Future) and not fut.done():
                    fut.set_exception(e)
                stop = isinstance(item, _Stop)
            if stop:
                return
            now = time.monotonic()
            if now - last_flush >= _FLUSH_EVERY_S:
                journal.flush()
                last_flush = now
            # Rebuild only between episodes: it is the slowest job (up to ~1 s for a whole
            # session on a loaded machine) and, run during play, it delays game-loop steps.
            if self._rebuild_pending and not journal and not self._steps and self._q.empty():
                self._rebuild_pending = not self._rebuild_session(abortable=True)

    def _take_steps(self, journal: StepJournal) -> None:
        """The steps logged since the last time, in order, each on its own (one that fails is
        logged and the others still go in)."""
        while self._steps:
            key, step = self._steps.popleft()
            try:
                journal.add(key, step)
            except Exception:
                log.exception("recorder %s: a step failed", self.record.id)

    def _handle(self, item, journal: StepJournal) -> bool:
        """Do one queued job (``None``: nothing queued); True when the worker should stop."""
        if isinstance(item, _End):
            steps = journal.take(item.key)
            try:
                item.done.set_result(self._write_episode(item.key, steps, item.summary, item.world))
            except Exception as e:
                item.done.set_exception(e)
            # The .rrd (or the error) is recorded; transitions are written next by the caller.
            if item.done.exception() is None:
                journal.written(item.key)
        elif isinstance(item, _Commit):
            self._episodes.append(item.rrd)
            self._next_step = item.next_step
        elif isinstance(item, _Abort):
            journal.set_aside(item.key)
        elif isinstance(item, _Rebuild):
            self._rebuild_pending = True
        elif isinstance(item, (_Barrier, _Stop)):
            journal.flush()
            if self._rebuild_pending:
                self._rebuild_session()
                self._rebuild_pending = False
            if isinstance(item, _Barrier):
                item.done.set_result(None)
            else:
                journal.close()
                return True
        return False

    def _stream(self):
        """(stream, its in-memory sink) of a new recording of this participant, /meta logged."""
        import rerun as rr

        s = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=self.record.id)
        sink = rerun_internals.sink_with_blueprint(s)
        rrd_format.log_meta(s, self.record, self.protocol)
        return s, sink

    def _write_episode(
        self, key: str, steps: list[StepRecord], summary: dict, world: dict | None = None
    ) -> dict:
        try:
            with GATE.held(urgent=True):
                return self._write_episode_file(key, steps, summary, world)
        except TimeoutError as e:  # rerun stuck: as good as a refused write
            raise failed(f"rrd/{key}.rrd", e) from e

    def _write_episode_file(
        self, key: str, steps: list[StepRecord], summary: dict, world: dict | None
    ) -> dict:
        rel = f"rrd/{key}.rrd"
        ordinal, step0 = len(self._episodes), self._next_step
        s, sink = self._stream()
        rrd_format.send_episode(s, key, steps, summary, world, step0, ordinal)
        data = rerun_internals.encoded(s, sink)
        atomic_write_bytes(inside(self.pdir, rel), data, check=check_rrd)
        return {
            "rrd": rel,
            "rrd_sha256": hashlib.sha256(data).hexdigest(),
            "global_step0": step0,
            "steps_logged": len(steps),
            "episode_ordinal": ordinal,
        }

    def _rebuild_session(self, abortable: bool = False) -> bool:
        """session.rrd = every completed episode's .rrd merged, written atomically.

        ``abortable``: give up (returning False, to retry later) as soon as anything is queued,
        e.g. the first step of the next episode, so that the rebuild never competes with play,
        or as soon as another recorder waits to write an episode file.
        """
        if not self._episodes or self._built == len(self._episodes):
            return True
        try:
            with GATE.held(urgent=False):
                return self._rebuild_file(abortable)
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
            sink = rerun_internals.sink_with_blueprint(s)
            for rel in episodes:
                if abortable and (self._steps or not self._q.empty() or GATE.urgent_waiting()):
                    s.disconnect()
                    return False
                s.send_chunks(rr.chunk.RrdReader(inside(self.pdir, rel)).stream())
            atomic_write_bytes(final, rerun_internals.encoded(s, sink), check=check_rrd)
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


def read_events(pdir: str | Path) -> list[dict]:
    """Every event of ``pdir/events.jsonl``; a torn last line is ignored and logged as a warning.

    Use ``read_events_checked`` to also get the warnings.
    """
    return read_jsonl(Path(pdir) / EVENTS)[0]


def read_events_checked(pdir: str | Path) -> tuple[list[dict], list[str]]:
    """(events, warnings): the warnings name the torn or malformed lines that were skipped."""
    return read_jsonl(Path(pdir) / EVENTS)
