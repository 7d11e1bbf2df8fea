"""One participant's session: an explicit state machine over the study, and its worker thread.

A package of small rooms: ``phases`` (the phases and ``TRANSITIONS``), ``texts`` (every sentence a
participant reads), ``view`` (the view model, a pure function of the state), ``reading`` (a pure
reading of ``events.jsonl``: where a participant stands), ``limits`` (the protocol's limits),
``episode`` (the runner: prepares, plays and fine-tunes, and returns what happened), ``worker``
(the one worker thread, named jobs), and ``Session`` itself (``core``: public calls, lock,
listeners, firing; ``lifetime``: busy, release, close, a withdrawal; ``jobs``: breaks, episodes,
limits and resume as the worker runs them).

The phases and the one table of moves between them: ``phases.py``.

A protocol with a ``[device]`` table starts a new participant at DEVICE_CHECK: the web layer
measures the page (``web/device_check.py``) and calls ``device_checked`` with the result
(``device.evaluate``), recorded as a ``device_check`` event.

``withdraw`` is not called by the page: the session fires it itself when the experimenter's
``withdrawn.json`` appears (``storage.ParticipantStore.withdraw``), at its next event, after the
episode being played, or within a second while idle; it then closes its recorder and releases
the participant's ``.session.lock``.

The episodes form one plan (``plan.episode_plan``): the practice block (solo, the human's action
is executed), then one block per condition in the participant's order, each with this
participant's own copy of that condition's copilot (a ``ConditionCopilot``: loading, replay data,
fine-tunes and learner state), shown under its neutral label.
Between two episodes the phase is BREAK: the last outcome is shown, the copilot that just played
is fine-tuned on this participant's transitions (``training=True``), a minimum pause passes, and
only then ``can_start``; the next episode starts on ``press_start`` only, never on a timer.

A break counts only once it was seen: each break has a ``break_id`` (in the view), the page
reports ``break_shown(break_id)`` once the break page is on screen, and the minimum pause runs
from that report, so keys typed at an episode's end cannot start the next one before its page
was drawn. The first episode of a block (a new copilot, or the practice) also needs a
deliberate start: ``press_start(deliberate=False)`` (a key held since before the page showed)
is refused there. Bots and tests act as the page and report the break themselves.

Aborted episodes: ``abort_episode(reason)`` (the web layer calls it when the participant's
page detached, reloaded, was taken over by another window, or was hidden or lost focus) stops
the game loop within a step; the attempt is recorded as ``episode_aborted`` with the reason,
the steps flown and what the page measured, its steps are kept aside by the recorder
(``rrd/<key>.aborted.jsonl``), it feeds no copilot and counts in no outcome, and the same
planned episode is played again as attempt + 1 with the same seed; the break page says why.

Limits: a break longer than the protocol's ``max_break_s`` ends it as ABANDONED, a session
longer than ``max_session_s`` (the study's maximum time: wall time since consent, across server
restarts) as TIMED_OUT (recorded, the participant's lock released, the page says so), checked
within a second while idle. ``seen()`` (any message from the page) keeps ``last_seen`` in
memory; it is written with the phase and episode events and, while idle, at most once a minute
in a ``heartbeat`` event.

In SURVEY every answer is recorded as it is given (``answer_survey``: a ``survey_answer`` event)
and the view carries the answers so far, so a reloaded page (or a session rebuilt after a server
restart, from those events) shows them again; ``submit_survey`` writes survey.json.

Threads: the web layer calls the public methods from viser's thread pool; one worker thread per
session runs everything slow (episodes through ``game_loop.run_episode``, fine-tuning, loading
copilots, preparing the next episode), so every public call returns at once. State is guarded by
one re-entrant lock; view events are emitted under it so listeners see them in order. Frames are
emitted from the worker without the lock (listeners must only copy and return). A job that
raises is recorded (an ``error`` event with the traceback's last line) and the page says the
session cannot go on (``SessionView.failed``); a fine-tune that raises only costs that fine-tune:
the copilot goes on from its last good checkpoint with every transition, and the break says so.
A write the disk refuses (``writes.WriteFailed``: full, read-only) stops the session instead:
``recording_failed`` is recorded if the log still takes it, the page says the study cannot
record (``RECORDING_FAILED_TEXT``) and no episode starts again (``_recording_failed``).

Resume: a Session built on a participant folder with events reads ``events.jsonl``
(``reading.read_log``, a pure function of the events) to find where the participant was; an
episode that started and never ended (the server died) gets an ``episode_aborted`` event and is
played again with the same number and seed, attempt + 1.
The copilot of each condition comes back from its latest fine-tuned checkpoint (sha256 checked
against the ``finetune`` event), its replay buffer from the saved ``transitions/*.npz`` and the
rest of its training (target, Adam, update count, sampler RNG) from the learner state saved with
that checkpoint, so its training goes on exactly as without the crash; a fine-tune that the crash
cut off is run again before the next start. A session the registry let go (``release``: ended,
or no page for a while; never while ``busy``) comes back the same way, its break's length kept.
"""

from importlib import import_module
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from study_server.server.game_loop import Frame
    from study_server.server.session.core import Session
    from study_server.server.session.phases import ENDED, TRANSITIONS, Event, Phase
    from study_server.server.session.texts import (
        ABANDONED_TEXT,
        FAULT_TEXT,
        FINETUNE_FAILED_TEXT,
        RECORDING_FAILED_TEXT,
        SCREENED_OUT_TEXT,
        TIMED_OUT_TEXT,
        WITHDRAWN_TEXT,
    )
    from study_server.server.session.view import SessionView, Terrain

# Name -> the module that defines it. Loaded on first use, so that the pure rooms (phases,
# reading, limits) import without the runtime (the game loop, torch, rerun): storage and idle
# read logs through them.
_WHERE = {
    "Frame": "study_server.server.game_loop",
    "Session": f"{__name__}.core",
    **dict.fromkeys(("ENDED", "TRANSITIONS", "Event", "Phase"), f"{__name__}.phases"),
    **dict.fromkeys(
        (
            "ABANDONED_TEXT",
            "FAULT_TEXT",
            "FINETUNE_FAILED_TEXT",
            "RECORDING_FAILED_TEXT",
            "SCREENED_OUT_TEXT",
            "TIMED_OUT_TEXT",
            "WITHDRAWN_TEXT",
        ),
        f"{__name__}.texts",
    ),
    **dict.fromkeys(("SessionView", "Terrain"), f"{__name__}.view"),
}


def __getattr__(name: str) -> object:
    if name in _WHERE:
        return getattr(import_module(_WHERE[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [  # = _WHERE's names
    "ABANDONED_TEXT",
    "ENDED",
    "FAULT_TEXT",
    "FINETUNE_FAILED_TEXT",
    "RECORDING_FAILED_TEXT",
    "SCREENED_OUT_TEXT",
    "TIMED_OUT_TEXT",
    "TRANSITIONS",
    "WITHDRAWN_TEXT",
    "Event",
    "Frame",
    "Phase",
    "Session",
    "SessionView",
    "Terrain",
]
