"""The protocol's two limits on an unattended session, as one rule for the live session and for
a participant judged from their log (``reading.LogState.over_limits``)."""

from __future__ import annotations

HEARTBEAT_S = 60.0  # while idle, last_seen reaches the log at most this often


def limit_passed(
    max_break_s: float, max_session_s: float, break_s: float, session_s: float
) -> tuple[str, float, float] | None:
    """(reason, limit, elapsed) of the limit passed, the break's first; None: neither.
    ``break_s``: the break's length so far (0 outside a break); ``session_s``: since consent."""
    if break_s > max_break_s:
        return "break_limit", max_break_s, break_s
    if session_s > max_session_s:
        return "session_limit", max_session_s, session_s
    return None
