"""`study-server drain`: a host of several taken out of the study for a restart, without cutting
anyone short (docs/deployment.md, "Draining a host").

``drain --data <the host's folder>`` marks the folder (``draining.json``); the host's entry
then tells the front it is draining (serving/host.py's load answer), and the front sends no new
arrival there: new recruiting IDs go to the other hosts, or wait when those are full. Everyone
the host already has still reaches it (a link's code, a recruiting ID it holds), so its sessions
go on to their end. The command waits until no participant holds a place on the host (in
session: from their first page until their session ends, or ``HOLD_S`` without an event of
theirs), says so, and exits 0: ``serve`` can be stopped and started again. A new start of
``serve`` takes arrivals again (the mark was for that restart: it says so and removes it);
``drain --off`` does it without a restart.

A file rather than a signal: every process of the host (``--workers``) and the command that
waits read the one data folder, with no process id to find, and the mark outlives a crash of
the entry while the host is still draining.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

from study_server.paths import DATA
from study_server.server.storage import ParticipantStore
from study_server.writes import atomic_write_json

DRAIN_FILE = "draining.json"


def draining(root: Path) -> bool:
    """Whether the data folder ``root`` is marked as draining."""
    return (Path(root) / DRAIN_FILE).exists()


def mark(root: Path) -> None:
    atomic_write_json(Path(root) / DRAIN_FILE, {"since": time.time()})


def unmark(root: Path) -> bool:
    """Take arrivals again; whether the folder was draining."""
    try:
        (Path(root) / DRAIN_FILE).unlink()
    except FileNotFoundError:
        return False
    return True


@dataclass
class DrainConfig:
    """Take this host out of the study for a restart: the front sends it no new arrival, its
    participants finish; waits until none is in session (docs/deployment.md)."""

    data: Path = DATA
    """The host's data folder (serve --data)."""
    off: bool = False
    """Take arrivals again without a restart (a new start of serve does it too)."""
    wait_s: float = 4 * 3600.0
    """Longest to wait for the host's participants to finish (then exit 1; the host stays
    draining); 0: do not wait."""
    poll_s: float = 5.0
    """How often to count them."""

    def run(self) -> None:
        from study_server.serving.host import participants_in_session

        if not self.data.is_dir():
            raise SystemExit(f"error: {self.data}: no such folder")
        if self.off:
            was = unmark(self.data)
            print(f"{self.data}: " + ("takes arrivals again" if was else "was not draining"))
            return
        mark(self.data)
        store = ParticipantStore(self.data)
        deadline = time.monotonic() + self.wait_s
        shown = None
        while (left := participants_in_session(store)) > 0:
            if left != shown:
                print(f"{self.data}: draining, {left} participant{'s' * (left != 1)} in session",
                      flush=True)  # fmt: skip
                shown = left
            if time.monotonic() >= deadline:
                if self.wait_s > 0:
                    print(f"{self.data}: still {left} in session after {self.wait_s:.0f} s; "
                          "it stays draining", file=sys.stderr)  # fmt: skip
                raise SystemExit(1 if self.wait_s > 0 else 0)
            time.sleep(self.poll_s)
        print(f"{self.data}: drained, nobody in session: restart serve now (its start takes "
              "arrivals again)", flush=True)  # fmt: skip
