"""Ctrl-C and SIGTERM as a flag that a serving process polls (``serve`` and its ``--workers``
entry)."""

from __future__ import annotations

import signal
import time


class StopSignal:
    """Ctrl-C or SIGTERM (a service manager's stop) as a flag that the main thread polls before
    it stops what it serves. The handler only sets the flag: a KeyboardInterrupt raised wherever the
    main thread happened to be could land inside an import (the monitor's, right after the
    start), leave the import lock held, and the stop then hung for ever on the bonus child's
    start. With ``second_stops_at_once``, a second signal stops the process there and then (the
    default action), as a second Ctrl-C should; without, it is ignored like the first."""

    POLL_S = 0.2

    def __init__(self, second_stops_at_once: bool = True) -> None:
        self.requested = False
        self._second_stops_at_once = second_stops_at_once
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._handle)

    def _handle(self, signum: int, frame: object) -> None:
        self.requested = True
        if self._second_stops_at_once:
            signal.signal(signum, signal.SIG_DFL)

    def wait(self) -> None:
        while not self.requested:
            time.sleep(self.POLL_S)
