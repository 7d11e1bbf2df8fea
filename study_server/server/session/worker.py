"""The session's one worker thread: named jobs in order, idle chores once a second.

Everything slow (episodes, fine-tunes, loading copilots, preparing the next episode) runs here
so that every public call of ``Session`` returns at once. Each job is submitted with its name,
which is what the log says failed (``error`` / ``recording_failed``'s ``where``).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable

from study_server.writes import WriteFailed

IDLE_POLL_S = 1.0  # while idle, the chores (withdrawal, limits, heartbeat) run this often


class Worker:
    """One thread running submitted jobs in order (see the module docstring).

    ``on_idle``: called when no job came for ``IDLE_POLL_S``. ``on_write_failed(e, where)``: a job
    (or the idle chores, ``where="idle"``) hit a write the disk refused. ``on_failed(e, where)``:
    a job raised anything else. ``stop``: once set, queued jobs are skipped (signals still fire).
    ``lock``: guards the count of jobs queued or running (``pending``).
    """

    def __init__(
        self,
        name: str,
        lock: threading.RLock,
        stop: threading.Event,
        on_idle: Callable[[], None],
        on_write_failed: Callable[[WriteFailed, str], None],
        on_failed: Callable[[Exception, str], None],
    ):
        self._lock, self._stop = lock, stop
        self._on_idle, self._on_write_failed, self._on_failed = on_idle, on_write_failed, on_failed
        self._jobs: queue.Queue = queue.Queue()
        self._pending = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    @property
    def pending(self) -> int:
        """Jobs queued or running."""
        with self._lock:
            return self._pending

    def submit(self, name: str, job: Callable[[], None]) -> None:
        with self._lock:
            self._pending += 1
        self._jobs.put(("job", name, job))

    def signal(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` once every job submitted before has run (even while stopping)."""
        self._jobs.put(("signal", "signal", fn))

    def finish(self, timeout: float) -> None:
        """End the thread after the jobs queued (skipped once ``stop`` is set)."""
        self._jobs.put((None, None, None))
        self._thread.join(timeout)

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        while True:
            try:
                kind, name, job = self._jobs.get(timeout=IDLE_POLL_S)
            except queue.Empty:
                try:
                    self._on_idle()  # one stat per second while idle
                except WriteFailed as e:
                    self._on_write_failed(e, "idle")
                continue
            if kind is None:
                return
            try:
                if kind == "job" and self._stop.is_set():
                    continue  # closing: start no more work (signals still fire)
                job()
            except WriteFailed as e:  # the disk refused a write: the session stops
                self._on_write_failed(e, name)
            except Exception as e:  # recorded; the participant's data so far is safe on disk
                self._on_failed(e, name)
            finally:
                if kind == "job":
                    with self._lock:
                        self._pending -= 1
