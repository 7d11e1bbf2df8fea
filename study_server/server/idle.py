"""Whether an unfinished participant has been away past the protocol's limits.

A live session ends itself as abandoned past ``max_break_s`` (a break) or ``max_session_s``
(since consent, any phase); see ``session/``. A participant whose session is not live (the
server, or the bot driving them, was killed; or the session was released from memory) is judged
here from their event log by the same two limits and the same reading of the log
(``session.reading.LogState.over_limits``), so that balanced assignment stops counting them as
in progress (``storage.choose_order``) and ``bot`` does not pick them up again. A participant
whose link was never opened, or who finished or ended (done, withdrawn, abandoned, screened
out), is not judged: the session limit runs from consent.
"""

from __future__ import annotations

import time

from study_server.server.protocol import Protocol
from study_server.server.session.reading import read_log


def idle_past_limits(events: list[dict], protocol: Protocol, now: float | None = None) -> bool:
    """True when the participant of ``events`` started (a phase was entered), has not finished,
    and a live session would have ended them by now: more than ``max_session_s`` since consent,
    or in a break with nothing recorded for more than ``max_break_s``. ``now``: unix time."""
    now = time.time() if now is None else now
    state = read_log(events, (), now)  # the limits need no plan
    return state.over_limits(protocol.max_session_s, protocol.max_break_s, now)
