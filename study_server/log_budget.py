"""Log lines about abuse, bounded: counted and summarised per client and per interval.

A hostile client can make the server note something per message or per connection (a wrong
code, a garbage frame, a refused handshake, a wrong monitor key); one line each was 1,810 lines
in 12 s. ``LogBudget.note(kind, who, line)`` writes ``line`` for the first note of a ``kind``
from a client (``who``: its address) in an interval of ``every_s``, and for at most
``clients_per_interval`` clients of that kind; the rest are only counted. The first note of a
kind after its interval has passed is preceded by one summary line of what was left out in the
interval before (how many, from how many clients, the most frequent ones). So however many
notes arrive, a kind writes at most ``clients_per_interval + 1`` lines per interval.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable

EVERY_S = 60.0
CLIENTS_PER_INTERVAL = 5
SHOWN_IN_SUMMARY = 3  # the most frequent clients a summary names


class LogBudget:
    """See the module docstring; thread-safe."""

    def __init__(
        self,
        logger: logging.Logger,
        every_s: float = EVERY_S,
        clients_per_interval: int = CLIENTS_PER_INTERVAL,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.log = logger
        self.every_s = every_s
        self.clients_per_interval = clients_per_interval
        self._clock = clock
        self._lock = threading.Lock()
        # kind -> (interval start, clients logged in it, notes left out in it by client)
        self._kinds: dict[str, tuple[float, set[str], Counter[str]]] = {}
        self.lines = 0  # lines written (the tests and the probe read it)

    def note(self, kind: str, who: str, line: str, level: int = logging.WARNING) -> None:
        summary = None
        with self._lock:
            now = self._clock()
            start, logged, left_out = self._kinds.get(kind, (now, set(), Counter()))
            if now - start >= self.every_s:
                summary = _summary(kind, left_out, now - start)
                start, logged, left_out = now, set(), Counter()
            write = who not in logged and len(logged) < self.clients_per_interval
            if write:
                logged.add(who)
            else:
                left_out[who] += 1
            self._kinds[kind] = (start, logged, left_out)
            self.lines += (summary is not None) + write
        if summary is not None:
            self.log.warning("%s", summary)
        if write:
            self.log.log(level, "%s", line)

    def flush(self) -> None:
        """Write the summaries of the intervals under way (at a stop)."""
        with self._lock:
            now = self._clock()
            kinds = self._kinds.items()
            summaries = [_summary(k, left, now - start) for k, (start, _, left) in kinds]
            self._kinds.clear()
        for s in summaries:
            if s is not None:
                self.log.warning("%s", s)


def _summary(kind: str, left_out: Counter[str], span_s: float) -> str | None:
    if not left_out:
        return None
    top = ", ".join(f"{who} {n}" for who, n in left_out.most_common(SHOWN_IN_SUMMARY))
    clients = len(left_out)
    more = f" and {clients - SHOWN_IN_SUMMARY} more" if clients > SHOWN_IN_SUMMARY else ""
    return (
        f"{sum(left_out.values())} more {kind} notes not logged in the last {span_s:.0f} s "
        f"from {clients} client{'s' if clients != 1 else ''} ({top}{more})"
    )
