"""How much play a participant has left, roughly: what the break page tells them.

The estimate is the participant's own pace so far (the median time from one episode's end to the
next, over their last episodes, so one long rest or a server restart does not swing it) times the
episodes left. Before any pace is known (the first two episodes), each episode counts as half its
time limit, from the protocol, plus the pause and a short rest. The survey is not timed here: a
guessed allowance per item (15 s once) said "about 4 minutes left" at the smoke protocol's last
break with 35 s to go, so the page names the number of questions instead.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise
from statistics import median

from study_server.server.game_loop import HZ
from study_server.server.plan import Slot

PACE_WINDOW = 10  # intervals between episode ends the pace is the median of
FIRST_GUESS_REST_S = 4.0  # a break before the pace is known: reading, the pause, a key press


def time_left_s(end_times: Sequence[float], remaining: Sequence[Slot], pause_s: float) -> float:
    """Seconds the ``remaining`` episodes will roughly take, given the wall times (s) at which the
    participant's episodes so far ended."""
    gaps = [b - a for a, b in pairwise(end_times[-PACE_WINDOW - 1 :])]
    if gaps:
        episodes = len(remaining) * median(gaps)
    else:
        episodes = sum(s.max_steps / HZ / 2 + pause_s + FIRST_GUESS_REST_S for s in remaining)
    return episodes
