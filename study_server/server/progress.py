"""How long a participant has left, roughly: what the break page tells them.

The estimate is the participant's own pace so far (the median time from one episode's end to the
next, over their last episodes, so one long rest or a server restart does not swing it) times the
episodes left, plus the survey. Before any pace is known (the first two episodes), each episode
counts as half its time limit plus a short rest.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise
from statistics import median

from study_server.server.game_loop import HZ
from study_server.server.plan import Slot

PACE_WINDOW = 10  # intervals between episode ends the pace is the median of
FIRST_GUESS_REST_S = 4.0  # a break before the pace is known: reading, the pause, a key press
SURVEY_S_PER_ITEM = 15.0  # reading and answering one Likert item


def time_left_s(
    end_times: Sequence[float], remaining: Sequence[Slot], pause_s: float, survey_items: int
) -> float:
    """Seconds the ``remaining`` episodes and the survey will roughly take, given the wall times
    (s) at which the participant's episodes so far ended."""
    gaps = [b - a for a, b in pairwise(end_times[-PACE_WINDOW - 1 :])]
    if gaps:
        episodes = len(remaining) * median(gaps)
    else:
        episodes = sum(s.max_steps / HZ / 2 + pause_s + FIRST_GUESS_REST_S for s in remaining)
    return episodes + survey_items * SURVEY_S_PER_ITEM
