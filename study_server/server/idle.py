"""Whether an unfinished participant has been away past the protocol's limits.

A live session ends itself as abandoned past ``max_break_s`` (a break) or ``max_session_s``
(since consent, any phase); see ``session/``. A participant whose session is not live (the
server, or the bot driving them, was killed; or the session was released from memory) is judged
here from their event log by the same two limits, so that balanced assignment stops counting
them as in progress (``storage.choose_order``) and ``bot`` does not pick them up again. A
participant whose link was never opened is not judged: the session limit runs from consent.
"""

from __future__ import annotations

import time

from study_server.server.protocol import Protocol

# Phases (``session.Phase`` values) in which the break limit applies: a resumed PLAYING is a break.
_BREAK_PHASES = ("break", "playing")


def idle_past_limits(events: list[dict], protocol: Protocol, now: float | None = None) -> bool:
    """True when the participant of ``events`` started (a phase was entered), has not finished,
    and a live session would have ended them by now: more than ``max_session_s`` since consent,
    or in a break with nothing recorded for more than ``max_break_s``. ``now``: unix time."""
    now = time.time() if now is None else now
    phases = [e for e in events if e.get("type") == "phase" and _is_time(e.get("t"))]
    if not phases or phases[-1].get("phase") in ("done", "withdrawn", "abandoned"):
        return False
    last = next(e["t"] for e in reversed(events) if _is_time(e.get("t")))  # the log is in order
    if now - phases[0]["t"] > protocol.max_session_s:
        return True
    return phases[-1].get("phase") in _BREAK_PHASES and now - last > protocol.max_break_s


def _is_time(t: object) -> bool:
    return isinstance(t, int | float) and not isinstance(t, bool)
