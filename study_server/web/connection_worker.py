"""The one worker thread of one connected page, shared by the participant app and the monitor.

Everything slow or order-sensitive for a page (session calls, GUI rebuilds, scene pushes) runs
on its worker, in the order it was posted; the callers (viser's event loop, its thread pool, the
sessions' threads) only post and return. Between tasks the worker calls ``idle`` (draw the latest
frame, ping the page) every ``wait_s()`` seconds at most, or as soon as something ``wake``s it.

The thread starts with the first task: a page that never says anything (an idle socket, one
refused later by the gate) costs no thread, and closing such a page starts none. One task that
raises is logged and the worker goes on: one bad update must not kill the page.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)

IDLE_WAIT_S = 0.5  # the longest wait between two ``idle`` calls by default


class ConnectionWorker:
    """One page's worker (see the module docstring); ``label`` names it in log lines."""

    def __init__(
        self,
        name: str,
        label: str,
        idle: Callable[[], None] = lambda: None,
        wait_s: Callable[[], float] = lambda: IDLE_WAIT_S,
    ):
        self.label = label
        self._idle = idle
        self._wait_s = wait_s
        self._tasks: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._wake = threading.Event()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._start_lock = threading.Lock()

    @property
    def started(self) -> bool:
        return self._thread.ident is not None

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def post(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` on the worker after what was posted before (any thread; returns at once)."""
        self._tasks.put(fn)
        if not self.started:
            with self._start_lock:
                if not self.started and not self._closed.is_set():
                    self._thread.start()
        self._wake.set()

    def wake(self) -> None:
        """Call ``idle`` soon (a new frame to draw); nothing if the worker has not started."""
        self._wake.set()

    def close(self, last: Callable[[], None] | None = None) -> None:
        """Run ``last`` after everything posted, then stop. A worker that never started has done
        nothing that needs undoing: it stays unstarted."""
        with self._start_lock:
            if not self.started:
                self._closed.set()
                return
        if last is not None:
            self.post(last)
        self.post(self._closed.set)

    def join(self, timeout: float) -> None:
        if self.started:
            self._thread.join(timeout)

    def _run(self) -> None:
        while not self._closed.is_set():
            self._wake.wait(self._wait_s())
            self._wake.clear()
            try:
                while True:
                    try:
                        task = self._tasks.get_nowait()
                    except queue.Empty:
                        break
                    task()
                    if self._closed.is_set():
                        return
                self._idle()
            except Exception:  # one bad update must not kill this page
                log.exception("%s: worker task failed", self.label)
