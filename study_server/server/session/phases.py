"""The session's phases and the one table of moves between them.

``TRANSITIONS`` is the whole state machine; any other (phase, event) pair is refused (the call
returns False and nothing changes)::

    DEVICE_CHECK --pass_device_check--> CONSENT   (only with the protocol's [device] table)
    DEVICE_CHECK --screen_out--> SCREENED_OUT     (terminal: the device is below the thresholds)
    CONSENT --accept_consent--> INSTRUCTIONS --finish_instructions--> BREAK
    BREAK --press_start (only when can_start)--> PLAYING
    PLAYING --episode_end--> BREAK             (more episodes to play)
    PLAYING --last_episode_end--> SURVEY       (the last episode of the last block)
    PLAYING --abort_episode--> BREAK           (the page went away: the attempt is replayed)
    SURVEY --submit_survey--> DONE             (the survey on disk: finished; the done page
                                               shows the debrief and the platform's code)
    any phase but PLAYING and the ended ones --withdraw--> WITHDRAWN   (terminal)
    any phase but PLAYING, DONE and the ended ones --abandon--> ABANDONED   (terminal: a break
    past max_break_s)
    the same phases --time_out--> TIMED_OUT   (terminal: the session past max_session_s, the
    study's maximum time)
"""

from __future__ import annotations

from enum import StrEnum


class Phase(StrEnum):
    DEVICE_CHECK = "device_check"  # before consent, with the protocol's [device] table
    CONSENT = "consent"
    INSTRUCTIONS = "instructions"
    BREAK = "break"  # between episodes (also before the first one of each block)
    PLAYING = "playing"
    SURVEY = "survey"
    DONE = "done"  # the survey is on disk: finished (the page shows the debrief and the code)
    WITHDRAWN = "withdrawn"  # the experimenter withdrew the participant (storage: withdraw)
    ABANDONED = "abandoned"  # a break past the protocol's max_break_s
    TIMED_OUT = "timed_out"  # the session past the protocol's max_session_s (its maximum time)
    SCREENED_OUT = "screened_out"  # the device check found the device below the thresholds


class Event(StrEnum):
    PASS_DEVICE_CHECK = "pass_device_check"
    SCREEN_OUT = "screen_out"
    ACCEPT_CONSENT = "accept_consent"
    FINISH_INSTRUCTIONS = "finish_instructions"
    PRESS_START = "press_start"
    EPISODE_END = "episode_end"
    LAST_EPISODE_END = "last_episode_end"
    SUBMIT_SURVEY = "submit_survey"
    WITHDRAW = "withdraw"
    ABORT_EPISODE = "abort_episode"
    ABANDON = "abandon"
    TIME_OUT = "time_out"


# Phases after which the session records nothing more.
ENDED = (Phase.WITHDRAWN, Phase.ABANDONED, Phase.TIMED_OUT, Phase.SCREENED_OUT)
# Phases in which a participant will never go on: finished, or ended. No session is built for
# the last two again; a withdrawn participant's session only says so.
FINISHED_OR_ENDED = (Phase.DONE, *ENDED)
# Phases in which the break limit runs (a PLAYING found in the log resumes as a break).
BREAK_PHASES = (Phase.BREAK, Phase.PLAYING)

TRANSITIONS: dict[tuple[Phase, Event], Phase] = {
    (Phase.DEVICE_CHECK, Event.PASS_DEVICE_CHECK): Phase.CONSENT,
    (Phase.DEVICE_CHECK, Event.SCREEN_OUT): Phase.SCREENED_OUT,
    (Phase.CONSENT, Event.ACCEPT_CONSENT): Phase.INSTRUCTIONS,
    (Phase.INSTRUCTIONS, Event.FINISH_INSTRUCTIONS): Phase.BREAK,
    (Phase.BREAK, Event.PRESS_START): Phase.PLAYING,
    (Phase.PLAYING, Event.EPISODE_END): Phase.BREAK,
    (Phase.PLAYING, Event.LAST_EPISODE_END): Phase.SURVEY,
    (Phase.PLAYING, Event.ABORT_EPISODE): Phase.BREAK,
    (Phase.SURVEY, Event.SUBMIT_SURVEY): Phase.DONE,
    # From anywhere but mid-episode (the episode ends first, so its data stays whole); from DONE
    # too: a participant may withdraw after finishing.
    **{
        (phase, Event.WITHDRAW): Phase.WITHDRAWN
        for phase in Phase
        if phase not in (Phase.PLAYING, *ENDED)
    },
    # Past a limit; never mid-episode (the episode ends first) and never after the end.
    **{
        (phase, event): end
        for phase in Phase
        if phase not in (Phase.PLAYING, Phase.DONE, *ENDED)
        for event, end in ((Event.ABANDON, Phase.ABANDONED), (Event.TIME_OUT, Phase.TIMED_OUT))
    },
}
