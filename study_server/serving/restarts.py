"""A serving process of ``serve --workers N`` that dies takes only its own participants down.

The entry restarts it at once, on the same port (the routes nginx has, and the redirects the
entry gave, stay right): the other workers and their participants never notice, and the dead
worker's participants' pages reconnect by themselves (viser's client retries its websocket)
and resume where they were, from their folders, as after any restart (an episode cut off is
played again). A worker that keeps dying is not restarted for ever: after ``MAX_RESTARTS``
within ``WINDOW_S`` the entry stops every worker and exits with an error, as before, for a
service manager to restart the whole.
"""

from __future__ import annotations

import logging
import time
from typing import Any

log = logging.getLogger(__name__)

MAX_RESTARTS = 5
WINDOW_S = 600.0


def restart_or_give_up(worker: Any) -> None:
    """``worker`` (a ``web.workers.Worker``) has exited: start it again, or SystemExit."""
    code = worker.proc.returncode
    recent = [t for t in worker.restarts if time.monotonic() - t < WINDOW_S]
    if len(recent) >= MAX_RESTARTS:
        raise SystemExit(
            f"error: serve worker {worker.index} exited with {code}, after {len(recent)} "
            f"restarts in {WINDOW_S / 60:.0f} minutes: stopping (see its output)"
        )
    worker.restart()
    print(
        f"study-server: worker {worker.index} exited with {code}: restarted (pid "
        f"{worker.proc.pid}); its participants resume when their pages reconnect",
        flush=True,
    )
