"""One participant's session: an explicit state machine over the study, and its worker thread.

Phases and the events that move between them (``TRANSITIONS`` is the whole table; any other
(phase, event) pair is refused: the call returns False and nothing changes)::

    DEVICE_CHECK --pass_device_check--> CONSENT   (only with the protocol's [device] table)
    DEVICE_CHECK --screen_out--> SCREENED_OUT     (terminal: the device is below the thresholds)
    CONSENT --accept_consent--> INSTRUCTIONS --finish_instructions--> BREAK
    BREAK --press_start (only when can_start)--> PLAYING
    PLAYING --episode_end--> BREAK             (more episodes to play)
    PLAYING --last_episode_end--> SURVEY       (the last episode of the last block)
    PLAYING --abort_episode--> BREAK           (the page went away: the attempt is replayed)
    SURVEY --submit_survey--> DEBRIEF --finish_debrief--> DONE
    any phase but PLAYING, ABANDONED and SCREENED_OUT --withdraw--> WITHDRAWN   (terminal)
    any phase but PLAYING, DONE and SCREENED_OUT --abandon--> ABANDONED   (terminal: idle past a
    limit)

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

Limits: a break longer than the protocol's ``max_break_s``, or a session longer than
``max_session_s`` (wall time since consent, across server restarts), ends it as ABANDONED
(recorded, the participant's lock released, the page says so), checked within a second while
idle. ``seen()`` (any message from the page) keeps ``last_seen`` in memory; it is written with
the phase and episode events and, while idle, at most once a minute in a ``heartbeat`` event.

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

Resume (``_restore``, a list of steps): a Session built on a participant folder with events
reads ``events.jsonl`` to find where the participant was; an episode that started and never
ended (the server died) gets an ``episode_aborted`` event and is played again with the same
number and seed, attempt + 1.
The copilot of each condition comes back from its latest fine-tuned checkpoint (sha256 checked
against the ``finetune`` event), its replay buffer from the saved ``transitions/*.npz`` and the
rest of its training (target, Adam, update count, sampler RNG) from the learner state saved with
that checkpoint, so its training goes on exactly as without the crash; a fine-tune that the crash
cut off is run again before the next start. A session the registry let go (``release``: ended,
or no page for a while; never while ``busy``) comes back the same way, its break's length kept.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np

from study_server.lander.env import PAD_Y, AveLunarLander
from study_server.provenance import code_version
from study_server.server.aborts import restart_text
from study_server.server.bonus_pool import BonusPool
from study_server.server.condition_copilot import ConditionCopilot, PendingFinetune
from study_server.server.game_loop import (
    Clock,
    EpisodeResult,
    EpisodeSetup,
    Frame,
    KeySource,
    LatestKeys,
    RealClock,
    make_frame,
    read_pose,
    run_episode,
)
from study_server.server.page_quality import PageQuality
from study_server.server.plan import Slot, derive_seed, episode_plan
from study_server.server.progress import time_left_s
from study_server.server.protocol import Protocol, SurveyItem
from study_server.server.recorder import Recorder, read_events
from study_server.server.storage import (
    ParticipantAbandoned,
    ParticipantRecord,
    ParticipantScreenedOut,
    ParticipantWithdrawn,
    SessionLock,
    inside,
    read_withdrawal,
)
from study_server.server.survey import check_answer, check_answers, draft_answers, write_survey
from study_server.writes import WriteFailed, free_bytes

log = logging.getLogger(__name__)

_WITHDRAWAL_POLL_S = 1.0  # an idle session looks for withdrawn.json this often

__all__ = [
    "ABANDONED_TEXT",
    "ENDED",
    "RECORDING_FAILED_TEXT",
    "SCREENED_OUT_TEXT",
    "TRANSITIONS",
    "WITHDRAWN_TEXT",
    "Event",
    "Frame",
    "Phase",
    "Session",
    "SessionView",
    "Terrain",
]


class Phase(StrEnum):
    DEVICE_CHECK = "device_check"  # before consent, with the protocol's [device] table
    CONSENT = "consent"
    INSTRUCTIONS = "instructions"
    BREAK = "break"  # between episodes (also before the first one of each block)
    PLAYING = "playing"
    SURVEY = "survey"
    DEBRIEF = "debrief"
    DONE = "done"
    WITHDRAWN = "withdrawn"  # the experimenter withdrew the participant (storage: withdraw)
    ABANDONED = "abandoned"  # idle past the protocol's max_break_s or max_session_s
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
    FINISH_DEBRIEF = "finish_debrief"
    WITHDRAW = "withdraw"
    ABORT_EPISODE = "abort_episode"
    ABANDON = "abandon"


# Phases after which the session records nothing more.
ENDED = (Phase.WITHDRAWN, Phase.ABANDONED, Phase.SCREENED_OUT)
TRANSITIONS: dict[tuple[Phase, Event], Phase] = {
    (Phase.DEVICE_CHECK, Event.PASS_DEVICE_CHECK): Phase.CONSENT,
    (Phase.DEVICE_CHECK, Event.SCREEN_OUT): Phase.SCREENED_OUT,
    (Phase.CONSENT, Event.ACCEPT_CONSENT): Phase.INSTRUCTIONS,
    (Phase.INSTRUCTIONS, Event.FINISH_INSTRUCTIONS): Phase.BREAK,
    (Phase.BREAK, Event.PRESS_START): Phase.PLAYING,
    (Phase.PLAYING, Event.EPISODE_END): Phase.BREAK,
    (Phase.PLAYING, Event.LAST_EPISODE_END): Phase.SURVEY,
    (Phase.PLAYING, Event.ABORT_EPISODE): Phase.BREAK,
    (Phase.SURVEY, Event.SUBMIT_SURVEY): Phase.DEBRIEF,
    (Phase.DEBRIEF, Event.FINISH_DEBRIEF): Phase.DONE,
    # From anywhere but mid-episode (the episode ends first, so its data stays whole); from DONE
    # too: a participant may withdraw after finishing.
    **{
        (phase, Event.WITHDRAW): Phase.WITHDRAWN
        for phase in Phase
        if phase not in (Phase.PLAYING, Phase.WITHDRAWN, Phase.ABANDONED, Phase.SCREENED_OUT)
    },
    # Idle past a limit; never mid-episode (the episode ends first) and never after the end.
    **{
        (phase, Event.ABANDON): Phase.ABANDONED
        for phase in Phase
        if phase not in (Phase.PLAYING, Phase.DONE, *ENDED)
    },
}

SCREENED_OUT_TEXT = (
    "**Thank you for your interest.** This study needs a computer with a physical keyboard, a "
    "large enough browser window and a smooth connection, and this device does not meet all of "
    "them, so the study cannot go on here. Nothing more is recorded; you may close this page."
)
WITHDRAWN_TEXT = "**This session has ended.** Thank you for your time; you may close this page."
# What a participant reads when the server failed them: never a condition name, never a trace.
FAULT_TEXT = (
    "**Something went wrong on our side.** What you did so far is saved. Please tell the "
    "experimenter; you can close this page."
)
# The disk refused a write (full?): nothing more can be recorded, so nothing more is played.
RECORDING_FAILED_TEXT = (
    "**The study cannot record right now.** What you did so far is saved. Please tell the "
    "experimenter; you can close this page."
)
FINETUNE_FAILED_TEXT = "The copilot could not learn from your last episode; it flies on as before."
ABANDONED_TEXT = (
    "**This session has ended** because it was left idle for too long. What you did so far is "
    "saved. Please contact the experimenter; you can close this page."
)
HEARTBEAT_S = 60.0  # while idle, last_seen reaches the log at most this often
# How telling an abort reason is: a later, higher one replaces an earlier one (see abort_episode).
ABORT_RANK = {"blurred": 0, "hidden": 1, "detached": 2, "reloaded": 2, "taken_over": 2}
ABORT_SETTLE_S = 0.25  # how long a "hidden" / "blurred" abort waits for a page-gone reason


def _abort_rank(reason: str) -> int:
    return ABORT_RANK.get(reason, 2)


@dataclass(frozen=True)
class SessionView:
    """Everything the page shows; condition names never appear here (only neutral labels)."""

    participant_id: str
    phase: Phase
    block_index: int | None  # 0 = practice, 1, 2 = copilot blocks
    block_title: str | None
    copilot_label: str | None  # None = solo
    episode: int  # 1-based within the block: the next one (BREAK) or the current one (PLAYING)
    episodes_in_block: int
    last_outcome: str | None
    training: bool
    can_start: bool
    message: str  # the page's text; in BREAK and PLAYING only a notice (the page draws the rest)
    survey: tuple[SurveyItem, ...] = ()
    failed: bool = False  # the server failed this session: the page shows ``message`` alone
    break_id: int = 0  # BREAK: which break this is; the page reports it on screen with it
    break_shown: bool = False  # BREAK: the page reported this break on screen
    survey_answers: dict[str, int] = field(default_factory=dict)  # SURVEY: given so far
    last_outcome_block: str | None = None  # the block title of the episode ``last_outcome`` ended
    plan_episode: int = 0  # 1-based over the whole session: the next (BREAK) or current episode
    plan_episodes: int = 0  # episodes in the whole session
    time_left_s: float | None = None  # BREAK: roughly how long the rest of the session takes


@dataclass(frozen=True)
class Terrain:
    """Ground polyline (m), the two flags' x (m) and the pad height (m) of one episode."""

    episode_key: str
    polyline: tuple[tuple[float, float], ...]
    flag_x: tuple[float, float]
    pad_y: float


@dataclass
class _Prepared:
    slot: Slot
    attempt: int
    env: AveLunarLander
    obs: np.ndarray
    terrain: Terrain


class Session:
    """One participant, from consent to done. See the module docstring."""

    def __init__(
        self,
        pdir: str | Path,
        record: ParticipantRecord,
        protocol: Protocol,
        *,
        clock: Clock | None = None,
        keys: KeySource | None = None,
        lock_sha256: str | None = None,  # the pre-registration lock served under (lock.py)
        bonus_pool: BonusPool | None = None,  # where deferred bonuses are settled (None: here)
    ):
        self.participant_id = record.id
        self.pdir = Path(pdir)
        self.record = record
        self.protocol = protocol
        self.clock: Clock = clock or RealClock()
        self.keys: KeySource = keys or LatestKeys()
        self.plan = episode_plan(protocol, record)
        self.survey_items = protocol.survey_items(record.labels, record.comparison_reversed)
        self.error: BaseException | None = None  # set when the worker failed (see _work)
        self.bonus_pool = bonus_pool

        self._lock = threading.RLock()
        self._listeners: list[Callable[[str, object], None]] = []
        self._stop = threading.Event()
        self._jobs: queue.Queue = queue.Queue()
        self._phase = Phase.CONSENT
        self._pos = 0  # plan index of the next (BREAK) or current (PLAYING) episode
        self._attempt = 1
        self._last_outcome: str | None = None
        self._training = False
        self._ready = False  # BREAK: next episode prepared, fine-tune done, pause elapsed
        self._prepared: _Prepared | None = None
        self._terrain: Terrain | None = None
        self._outcomes: list[tuple[int, str | None, str]] = []  # (block, label, outcome)
        self._end_times: list[float] = []  # wall time of each episode's end (the pace, progress)
        self._draft: dict[str, int] = {}  # SURVEY: the answers given so far (survey_answer events)
        self._fault: str | None = None  # what the page says after a failed job (see _work)
        self._fault_text = FAULT_TEXT  # ... RECORDING_FAILED_TEXT when the disk refused a write
        self._finetune_failed = False  # the last fine-tune failed; the BREAK page says so
        self._copilots = {
            name: ConditionCopilot(
                spec,
                protocol.control(name),
                self.pdir,
                seed=derive_seed(record.seeds["copilot"], index),
                load_arrays=self._load_transitions,
            )
            for index, (name, spec) in enumerate(protocol.conditions.items())
        }
        self.loop_stats: list[EpisodeResult] = []  # last episodes' timing (bench reads it)
        self.quality = PageQuality()  # what the page measures during each episode (web layer)
        self._closed = False
        self._break_id = 0  # +1 at every break
        self._break_since = 0.0  # clock time the break began
        self._shown_at: float | None = None  # clock time the page reported the break on screen
        self._episode_stop = threading.Event()  # set to stop the episode in play (abort, close)
        self._abort_reason: str | None = None
        self._abort_changed = threading.Event()
        self._restart_reason: str | None = None  # the last attempt was aborted: the break says so
        self._last_seen: float | None = None  # unix time of the page's last message
        self._seen_logged: float | None = None  # the last last_seen written to the log
        self._heartbeat_at = time.monotonic()
        self._started_wall = time.time()  # consent (from the log when resumed)
        self._pending = 0  # worker jobs queued or running (``busy``)
        self._unattended_since: float | None = time.monotonic()  # no listener since (``release``)
        self._break_carried_s = 0.0  # the break's length before a ``release`` (``_restore``)

        marker = read_withdrawal(self.pdir)
        if marker is not None and marker.get("data_deleted"):
            raise ParticipantWithdrawn(f"{record.id} withdrew and their data was deleted")
        self._session_lock = SessionLock(self.pdir)  # one live session per participant
        events = read_events(self.pdir)  # before the recorder appends anything
        if _last_phase(events) == Phase.ABANDONED:
            self._session_lock.release()
            raise ParticipantAbandoned(f"{record.id}'s session was abandoned")
        if _last_phase(events) == Phase.SCREENED_OUT:
            self._session_lock.release()
            raise ParticipantScreenedOut(f"{record.id} was screened out by the device check")
        try:
            self.recorder = Recorder(self.pdir, record, protocol)
        except BaseException:
            self._session_lock.release()
            raise
        try:
            # The server that runs this session, which may be newer than the one that created
            # the participant (participant.json's code_version).
            self.recorder.event(
                "session_open", code_version=code_version(), lock_sha256=lock_sha256
            )
            pending = self._restore(events)
        except WriteFailed:  # the disk refuses the log: no session (the page says why)
            self.recorder.close()
            self._session_lock.release()
            raise
        self._worker = threading.Thread(target=self._work, name=f"session-{record.id}", daemon=True)
        self._worker.start()
        if self._withdraw_if_marked():
            return
        if self._phase == Phase.BREAK:
            self._begin_break(pending)
        elif pending is not None:  # died after the last episode, before its fine-tune
            self._submit(lambda: self._finetune(pending))

    # ------------------------------------------------------------ public API (any thread)

    def view(self) -> SessionView:
        with self._lock:
            return self._view_locked()

    def terrain(self) -> Terrain | None:
        """The terrain of the current or next episode (None outside the game phases)."""
        return self._terrain

    def outcomes(self) -> list[tuple[int, str | None, str]]:
        """(block, label, outcome) of every episode completed so far, in order."""
        with self._lock:
            return list(self._outcomes)

    def device_checked(self, result: dict) -> bool:
        """DEVICE_CHECK -> CONSENT when ``result["passed"]`` (``device.evaluate``'s fields,
        recorded as a ``device_check`` event), else -> SCREENED_OUT (terminal: the participant
        is let go of at once). False outside the device check."""
        with self._lock:
            if self._phase != Phase.DEVICE_CHECK or self._withdraw_if_marked():
                return False
            self.recorder.event("device_check", **result)
            if result.get("passed"):
                return self._fire(Event.PASS_DEVICE_CHECK)
            self._fire(Event.SCREEN_OUT)
            self._submit(self._release)  # nothing more is recorded
            return True

    def accept_consent(self) -> bool:
        return self._fire(Event.ACCEPT_CONSENT)

    def finish_instructions(self) -> bool:
        with self._lock:
            if not self._fire(Event.FINISH_INSTRUCTIONS):
                return False
            self._begin_break(None)
            return True

    def set_keys(self, mask: int, seq: int, client_ms: float) -> None:
        """The browser's held-key mask; trivial and thread-safe (one atomic tuple store)."""
        self.keys.set(mask, seq, client_ms)

    def press_start(self, break_id: int | None = None, deliberate: bool = True) -> bool:
        """BREAK -> PLAYING when ``can_start``; otherwise ignored (returns False).

        ``break_id``: the break the page had reported on screen when the key went down (None:
        the current one); a key typed before the page showed this break names an older one and
        is ignored. ``deliberate``: no key held since before the page showed the break; the
        first episode of a block starts only on a deliberate key.
        """
        with self._lock:
            slot = self._slot()
            if (
                self._phase != Phase.BREAK
                or not self._ready
                or self._training
                or self._fault is not None
                or (break_id is not None and break_id != self._break_id)
                or (slot is not None and slot.episode == 1 and not deliberate)
            ):
                log.debug("%s: press_start ignored in %s", self.participant_id, self._phase)
                return False
            try:
                self.recorder.check()  # a write between episodes failed: play nothing more
            except WriteFailed as e:
                self._recording_failed(e, "press_start")
                return False
            self._ready = False
            self._fire(Event.PRESS_START)
            self._submit(self._play)
            return True

    def break_shown(self, break_id: int | None = None) -> bool:
        """The page reports the break ``break_id`` (None: the current one) on screen: the
        minimum pause starts now. Only the first report of a break counts (returns True)."""
        with self._lock:
            if self._phase != Phase.BREAK or self._shown_at is not None:
                return False
            if break_id is not None and break_id != self._break_id:
                return False
            self._shown_at = self.clock.now()
            self._emit_view()
            self._submit(lambda b=self._break_id: self._pause_job(b))
            return True

    def abort_episode(self, reason: str) -> bool:
        """Stop the episode in play (the participant's page went away): recorded as
        ``episode_aborted`` with ``reason`` and replayed. False when no episode is playing.

        A page being closed is hidden (and blurred) a moment before it goes, so a "hidden" or
        "blurred" abort waits ``ABORT_SETTLE_S`` for a more telling reason (``ABORT_RANK``)
        before it is recorded; the game stops at once either way."""
        with self._lock:
            if self._phase != Phase.PLAYING:
                return False
            old = self._abort_reason
            if old is not None and _abort_rank(reason) <= _abort_rank(old):
                return False
            self._abort_reason = reason
            self._episode_stop.set()
            self._abort_changed.set()
            log.info("%s: episode aborted (%s)", self.participant_id, reason)
            return True

    def seen(self) -> None:
        """The page sent something (any message): trivial, thread-safe, nothing written."""
        self._last_seen = time.time()

    def last_seen(self) -> float | None:
        """Unix time of the page's last message (None: none yet); read-only, for the
        experimenter's monitor (web/monitor.py), which gets the rest from ``view()``."""
        return self._last_seen

    def answer_survey(self, item_id: str, value: int) -> bool:
        """One survey answer as it is given: recorded (``survey_answer``), shown again after a
        reload. False outside the survey; SurveyError for an unknown item or a value off-scale."""
        with self._lock:
            if self._phase != Phase.SURVEY:
                log.debug("%s: survey answer ignored in %s", self.participant_id, self._phase)
                return False
            item, value = check_answer(self.survey_items, item_id, value)
            try:
                self.recorder.event("survey_answer", item=item, value=value)
            except WriteFailed as e:
                self._recording_failed(e, "answer_survey")
                return False
            self._draft[item] = value
            return True

    def submit_survey(self, answers: dict[str, int]) -> bool:
        """SURVEY -> DEBRIEF with every item answered; raises SurveyError naming what is wrong."""
        with self._lock:
            if self._phase != Phase.SURVEY:
                log.debug("%s: survey ignored in %s", self.participant_id, self._phase)
                return False
            clean = check_answers(self.survey_items, answers)
            try:
                write_survey(self.pdir, self.protocol, self.record, clean, self.survey_items)
                self.recorder.event("survey", answers=clean)
            except WriteFailed as e:
                self._recording_failed(e, "submit_survey")
                return False
            return self._fire(Event.SUBMIT_SURVEY)

    def finish_debrief(self) -> bool:
        return self._fire(Event.FINISH_DEBRIEF)

    def add_listener(self, fn: Callable[[str, object], None]) -> Callable[[], None]:
        """Subscribe to ("view", SessionView), ("frame", Frame), ("terrain", Terrain)."""
        with self._lock:
            self._listeners.append(fn)
            self._unattended_since = None

        def unsubscribe() -> None:
            with self._lock:
                if fn in self._listeners:
                    self._listeners.remove(fn)
                if not self._listeners and self._unattended_since is None:
                    self._unattended_since = time.monotonic()

        return unsubscribe

    @property
    def busy(self) -> bool:
        """An episode in play, a fine-tune, or any worker job queued or running."""
        with self._lock:
            return self._pending > 0 or self._phase == Phase.PLAYING

    def unattended_s(self) -> float:
        """Seconds since the last listener (a page, a bot) unsubscribed; 0 while one listens."""
        since = self._unattended_since
        return 0.0 if since is None else time.monotonic() - since

    def release(self, reason: str) -> None:
        """Let the session go from memory (``SessionRegistry``: it ended, or no page followed it
        for a while); recorded as ``released`` and closed. Only when not ``busy``: the next
        session built from the log resumes exactly here (a break goes on counting its length)."""
        with self._lock:
            if not self._closed and self._phase not in ENDED:
                extra = {}
                if self._phase == Phase.BREAK:
                    extra["break_s"] = round(self.clock.now() - self._break_since, 3)
                self.recorder.event(
                    "released", reason=reason, phase=self._phase.value, **extra,
                    last_seen=self._seen_for_log(),
                )  # fmt: skip
        self.close()
        # A page may hold this object a while longer (and its threads' cycles wait for the
        # garbage collector): the big parts go now, the copilots' replay buffers first.
        for cc in self._copilots.values():
            cc.discard()
        self._prepared = None

    def close(self, timeout: float = 30.0) -> None:
        """Stop the worker (an episode in progress is recorded as aborted), flush the recorder."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        with self._lock:  # an episode in play stops now (see _play)
            self._episode_stop.set()
        self._jobs.put((None, None))
        self._worker.join(timeout)
        if self._worker.is_alive():
            log.warning("%s: worker still busy after %.0f s", self.participant_id, timeout)
        self.recorder.close()
        self._session_lock.release()

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until the worker has no job queued or running (tests and bots)."""
        if self._closed:  # a closed worker runs nothing more: wait for it to end
            self._worker.join(timeout)
            return not self._worker.is_alive()
        done = threading.Event()
        self._jobs.put(("signal", done.set))
        return done.wait(timeout)

    # ------------------------------------------------------------ state machine

    def _fire(self, event: Event, by: str | None = None) -> bool:
        try:
            return self._fire_unchecked(event, by)
        except WriteFailed as e:  # the phase stays as the log has it
            self._recording_failed(e, event.value)
            return False

    def _fire_unchecked(self, event: Event, by: str | None) -> bool:
        with self._lock:
            if event != Event.WITHDRAW and self._withdraw_if_marked():
                return False
            target = TRANSITIONS.get((self._phase, event))
            if target is None:
                log.debug("%s: %s refused in %s", self.participant_id, event, self._phase)
                return False
            self._enter(target, by or event.value)
            return True

    def _enter(self, phase: Phase, by: str) -> None:
        # Called with the lock held. The phase event is fsynced before anyone sees the new view,
        # and the phase changes only once it is (a refused write leaves it as the log has it).
        prev = self._phase
        self.recorder.event(
            "phase", phase=phase.value, prev=prev.value, by=by, last_seen=self._seen_for_log()
        )
        self._phase = phase
        if phase not in (Phase.BREAK, Phase.PLAYING):
            self._terrain = None
        self._emit_view()

    def _withdraw_if_marked(self) -> bool:
        """If the experimenter withdrew the participant, end the session now; True if ended."""
        with self._lock:
            if self._phase in ENDED:
                return True
            if (self._phase, Event.WITHDRAW) not in TRANSITIONS:
                return False  # mid-episode: checked again when it ends
            marker = read_withdrawal(self.pdir)
            if marker is None:
                return False
            self.recorder.event("withdrawn", reason=marker.get("reason", ""), by="experimenter")
            self._ready, self._training = False, False
            self._fire(Event.WITHDRAW)
            # Nothing more will be recorded: let go of the participant now (a deletion waits for
            # it), after any job already queued.
            self._submit(self._release)
            return True

    def _release(self) -> None:
        self.recorder.close()
        self._session_lock.release()

    # ------------------------------------------------------------ limits and last_seen

    def _seen_for_log(self) -> float | None:
        """``last_seen`` for an event being written (unix s, 0.01 s); remembers it was logged."""
        seen = self._last_seen
        self._seen_logged = seen
        return None if seen is None else round(seen, 2)

    def _idle_checks(self) -> None:
        """The worker's once-a-second chores while idle: withdrawal, limits, heartbeat."""
        if self._withdraw_if_marked() or self._abandon_if_over():
            return
        seen = self._last_seen
        if (
            seen is not None
            and seen != self._seen_logged
            and time.monotonic() - self._heartbeat_at >= HEARTBEAT_S
        ):
            self._heartbeat_at = time.monotonic()
            with self._lock:
                if self._phase not in ENDED:
                    self.recorder.event("heartbeat", last_seen=self._seen_for_log())

    def end_if_over_limits(self) -> bool:
        """End the session as ABANDONED now if it is past the protocol's limits (the worker
        checks once a second while idle; the registry asks at once when it wakes a session
        for this); True if it is."""
        return self._abandon_if_over()

    def _abandon_if_over(self) -> bool:
        """End the session as ABANDONED past ``max_break_s`` or ``max_session_s``; True if so."""
        with self._lock:
            if (self._phase, Event.ABANDON) not in TRANSITIONS:
                return False
            p = self.protocol
            session_s = time.time() - self._started_wall
            break_s = self.clock.now() - self._break_since if self._phase == Phase.BREAK else 0.0
            if break_s > p.max_break_s:
                reason, limit, took = "break_limit", p.max_break_s, break_s
            elif session_s > p.max_session_s:
                reason, limit, took = "session_limit", p.max_session_s, session_s
            else:
                return False
            self.recorder.event(
                "abandoned", reason=reason, limit_s=limit, elapsed_s=round(took, 1),
                phase=self._phase.value, last_seen=self._seen_for_log(),
            )  # fmt: skip
            log.info(
                "%s: abandoned (%s: %.0f s > %.0f s)", self.participant_id, reason, took, limit
            )
            self._ready, self._training = False, False
            self._fire(Event.ABANDON)
            self._submit(self._release)  # nothing more is recorded: let go of the participant
            return True

    def _slot(self) -> Slot | None:
        return self.plan[self._pos] if self._pos < len(self.plan) else None

    def _view_locked(self) -> SessionView:
        phase = self._phase
        slot = self._slot() if phase in (Phase.BREAK, Phase.PLAYING) else None
        training = self._training and phase == Phase.BREAK
        can_start = (
            phase == Phase.BREAK and self._ready and not self._training and self._fault is None
        )
        survey = phase == Phase.SURVEY
        last_block = self._outcomes[-1][0] if self._outcomes else None
        left = None
        if phase == Phase.BREAK:
            left = time_left_s(
                self._end_times, self.plan[self._pos :], self.protocol.pause_s,
                len(self.survey_items),
            )  # fmt: skip
        return SessionView(
            participant_id=self.participant_id,
            phase=phase,
            block_index=slot.block if slot else None,
            block_title=self._block_title(slot.block) if slot else None,
            copilot_label=slot.label if slot else None,
            episode=slot.episode if slot else 0,
            episodes_in_block=slot.episodes if slot else 0,
            last_outcome=self._last_outcome,
            training=training,
            can_start=can_start,
            message=self._message(phase),
            survey=self.survey_items if survey else (),
            failed=self._fault is not None,
            break_id=self._break_id if phase == Phase.BREAK else 0,
            break_shown=phase == Phase.BREAK and self._shown_at is not None,
            survey_answers=dict(self._draft) if survey else {},
            last_outcome_block=self._block_title(last_block) if last_block is not None else None,
            plan_episode=slot.index + 1 if slot else 0,
            plan_episodes=len(self.plan),
            time_left_s=left,
        )

    def _block_title(self, block: int) -> str:
        if block == 0:
            return "Practice"
        return f"Block {block} of {len(self.record.order)}"

    def _message(self, phase: Phase) -> str:
        texts = self.protocol.texts
        if self._fault is not None:
            return self._fault_text
        if phase == Phase.CONSENT:
            return texts.get("consent", "")
        if phase == Phase.INSTRUCTIONS:
            return texts.get("instructions", "")
        if phase == Phase.DEBRIEF:
            return texts.get("debrief", "")
        if phase == Phase.SURVEY:
            first = self.survey_items[0]
            lo, hi = first.anchors
            return f"Please answer every question (1 = {lo}, {first.scale} = {hi})."
        if phase == Phase.DONE:
            return "**Thank you!** The session is complete; you may close this page."
        if phase == Phase.WITHDRAWN:
            return WITHDRAWN_TEXT
        if phase == Phase.ABANDONED:
            return ABANDONED_TEXT
        if phase == Phase.SCREENED_OUT:
            return SCREENED_OUT_TEXT
        if phase == Phase.BREAK and self._restart_reason is not None:
            return restart_text(self._restart_reason)
        if phase == Phase.BREAK and self._finetune_failed:
            return FINETUNE_FAILED_TEXT
        return ""

    # ------------------------------------------------------------ listeners

    def _emit(self, kind: str, payload: object) -> None:
        for fn in list(self._listeners):
            try:
                fn(kind, payload)
            except Exception:  # a broken page must never stop the game or lose data
                log.exception("%s: %s listener failed", self.participant_id, kind)

    def _emit_view(self) -> None:
        with self._lock:
            self._emit("view", self._view_locked())

    def _emit_frame(self, frame: Frame) -> None:
        self._emit("frame", frame)

    # ------------------------------------------------------------ worker jobs

    def _submit(self, job: Callable[[], None]) -> None:
        with self._lock:
            self._pending += 1
        self._jobs.put(("job", job))

    def _work(self) -> None:
        while True:
            try:
                kind, job = self._jobs.get(timeout=_WITHDRAWAL_POLL_S)
            except queue.Empty:
                try:
                    self._idle_checks()  # one stat per second while idle
                except WriteFailed as e:
                    self._recording_failed(e, "idle")
                continue
            if kind is None:
                return
            try:
                if kind == "job" and self._stop.is_set():
                    continue  # closing: start no more work (wait_idle signals still fire)
                job()
            except WriteFailed as e:  # the disk refused a write: stop here (see _recording_failed)
                self._recording_failed(e, _job_name(job))
            except Exception as e:  # record it; the participant's data so far is safe on disk
                log.exception("%s: worker job failed", self.participant_id)
                self.error = e
                self.recorder.event("error", where=_job_name(job), message=_last_line(e))
                with self._lock:
                    self._fault = _last_line(e)
                    self._emit_view()
            finally:
                if kind == "job":
                    with self._lock:
                        self._pending -= 1

    def _recording_failed(self, e: WriteFailed, where: str) -> None:
        """The disk refused a write: record it if the log still can, and stop the session (no
        episode starts again; the page says the study cannot record). Once per session."""
        with self._lock:
            if self._fault_text == RECORDING_FAILED_TEXT:
                return
            log.error("%s: recording failed in %s: %s", self.participant_id, where, e)
            self.error = e
            self._fault, self._fault_text = str(e), RECORDING_FAILED_TEXT
            self._ready = False
            try:
                free_mb = round(free_bytes(self.pdir) / 1e6, 3)
                self.recorder.event(
                    "recording_failed", where=where, message=str(e), free_mb=free_mb
                )
            except (OSError, ValueError) as again:  # the log is refused too: the page still says
                log.error("%s: recording_failed not recorded: %s", self.participant_id, again)
            self._emit_view()

    def _begin_break(self, pending: PendingFinetune | None) -> None:
        """Entering BREAK: fine-tune (if due), prepare the next episode; the pause runs from
        the page's report that the break is on screen (``break_shown``)."""
        with self._lock:
            self._ready = False
            self._training = pending is not None
            self._break_id += 1
            self._break_since = self.clock.now() - self._break_carried_s
            self._break_carried_s = 0.0
            self._shown_at = None
            self._emit_view()
        self._submit(lambda: self._break_job(pending))

    def _break_job(self, pending: PendingFinetune | None) -> None:
        if pending is not None:
            self._finetune(pending)
        with self._lock:
            self._training = False
            slot, attempt = self._slot(), self._attempt
            if pending is not None:
                self._emit_view()
        if slot is None:
            return
        self._prepare(slot, attempt)

    def _pause_job(self, break_id: int) -> None:
        """Queued by ``break_shown`` (so after this break's ``_break_job``): the pause from the
        report on, then ``can_start``."""
        with self._lock:
            shown_at = self._shown_at
        if shown_at is None:
            return
        self.clock.sleep_until(shown_at + self.protocol.pause_s, self._stop)
        with self._lock:
            if self._stop.is_set() or self._phase != Phase.BREAK or self._break_id != break_id:
                return
            self._ready = True
            self._emit_view()

    def _prepare(self, slot: Slot, attempt: int) -> None:
        """Build and reset the next episode's env (its terrain can be drawn during the break)."""
        if slot.condition is not None:
            self._copilots[slot.condition].copilot()  # load (and restore) it now, not at start
        env = AveLunarLander(solo=False, max_steps=slot.max_steps)
        obs, _ = env.reset(seed=self._env_seed(slot))
        key = slot.key(attempt)
        terrain = Terrain(
            episode_key=key,
            polyline=tuple((float(x), float(y)) for x, y in env.terrain),
            flag_x=(float(env.helipad_x1), float(env.helipad_x2)),
            pad_y=float(PAD_Y),
        )
        with self._lock:
            self._prepared = _Prepared(slot, attempt, env, obs, terrain)
            self._terrain = terrain
        self._emit("terrain", terrain)
        self._emit_frame(make_frame(env, key, 0, 1, 0))  # the lander at its start, engines off

    def _env_seed(self, slot: Slot) -> int:
        return derive_seed(self.record.seeds["env"], slot.block, slot.episode)

    def _play(self) -> None:
        prep = self._prepared
        assert prep is not None, "press_start without a prepared episode"
        slot, key = prep.slot, prep.slot.key(prep.attempt)
        cc = self._copilots[slot.condition] if slot.condition else None
        copilot = cc.copilot() if cc is not None else None
        info = {
            "episode_key": key,
            "block": slot.block,
            "condition": slot.condition,
            "label": slot.label,
            "episode": slot.episode,
            "attempt": prep.attempt,
            "seed": self._env_seed(slot),
            "copilot_sha256": copilot.sha256 if copilot is not None else None,
        }
        terrain = prep.terrain
        # The scene as recorded (episode_start and the episode's .rrd): the analysis and the rerun
        # viewer need not rebuild it from the seed. The env is reset, not yet stepped.
        world = {
            "terrain": [list(pt) for pt in terrain.polyline],
            "flag_x": list(terrain.flag_x),
            "pad_y": terrain.pad_y,
            "pad_chunk": int(prep.env.pad_chunk),
            "start_pose": list(read_pose(prep.env)),
        }
        with self._lock:
            # A new event per episode: a close() from now on stops this one (see close).
            self._abort_reason = None
            stop = self._episode_stop = threading.Event()
            if self._stop.is_set():
                stop.set()
            now = self.clock.now()
            shown = self._shown_at if self._shown_at is not None else now
            timing = {
                "break_s": round(now - self._break_since, 3),  # break began -> this start
                "break_shown_s": round(shown - self._break_since, 3),  # -> the page showed it
                "last_seen": self._seen_for_log(),
            }
            self._restart_reason = None
        self.recorder.event("episode_start", max_steps=slot.max_steps, **world, **info, **timing)
        self.keys.reset(derive_seed(self.record.seeds["pilot"], slot.block, slot.episode))
        emp_seed = derive_seed(self.record.seeds["empowerment"], slot.block, slot.episode)
        setup = EpisodeSetup(
            key=key,
            env=prep.env,
            obs=prep.obs,
            keys=self.keys,
            recorder=self.recorder,
            copilot=copilot,
            spec=cc.control if cc is not None else None,
            bonus=cc.control.bonus(emp_seed) if cc is not None else None,
            on_frame=self._emit_frame,
            bonus_pool=self.bonus_pool,
        )
        self.quality.begin(key)
        result = run_episode(setup, self.clock, stop)
        quality = self.quality.finish()
        self.loop_stats = [*self.loop_stats[-49:], result]
        if result.outcome is None:  # aborted or closed: the attempt is lost and replayed
            self._aborted(prep, info, result.steps, quality)
            return
        summary = {
            **{k: v for k, v in info.items() if k != "episode_key"},  # the recorder adds it
            "outcome": result.outcome,
            "steps": result.steps,
            "return": result.env_return,
            "copilot_return": result.copilot_return,
            "c_emp": cc.control.c_emp if cc is not None else 0.0,
            "estimator": cc.spec.estimator if cc is not None else None,
            "late_steps": result.late_steps,
            "reanchors": result.reanchors,
            **quality,
            "last_seen": self._seen_for_log(),
        }
        self.recorder.end_episode(key, summary, result.transitions, world)
        if slot.ends_block:
            self.recorder.rebuild_session_soon()  # per block: a rebuild re-reads every episode
        pending = None
        if cc is not None and cc.spec.finetune:
            cc.feed(key, result.transitions)
            pending = PendingFinetune(cc.name, key, result.steps)
        with self._lock:
            self._outcomes.append((slot.block, slot.label, result.outcome))
            self._end_times.append(time.time())
            self._last_outcome = result.outcome
            self._pos += 1
            self._attempt = 1
            self._prepared = None
            self._training, self._ready = pending is not None, False  # the BREAK view's flags
            last = self._pos >= len(self.plan)
            self._fire(Event.LAST_EPISODE_END if last else Event.EPISODE_END)
            if not last and not self._withdraw_if_marked():
                self._begin_break(pending)
        if last and pending is not None:
            self._finetune(pending)  # keeps the record complete: one checkpoint per episode
            with self._lock:
                self._training = False

    def _aborted(self, prep: _Prepared, info: dict, steps: int, quality: dict) -> None:
        """An attempt stopped before its end: recorded (its steps kept aside), fed to no copilot,
        counted in no outcome; unless the session is closing, a break, then the same planned
        episode again as attempt + 1 (same seeds)."""
        with self._lock:
            reason = self._abort_reason or "closed"
            self._abort_changed.clear()
        while _abort_rank(reason) < ABORT_RANK["detached"] and self._abort_changed.wait(
            ABORT_SETTLE_S
        ):
            with self._lock:
                reason = self._abort_reason or "closed"
                self._abort_changed.clear()
        self.recorder.event(
            "episode_aborted", reason=reason, steps=steps, **info, **quality,
            last_seen=self._seen_for_log(),
        )  # fmt: skip
        self.recorder.abort_episode(info["episode_key"])
        if reason == "closed":
            return  # the next session replays it (``_restore_position``)
        with self._lock:
            self._attempt = prep.attempt + 1
            self._prepared = None
            self._restart_reason = reason
            self._last_outcome = None
            self._fire(Event.ABORT_EPISODE)
            if not self._withdraw_if_marked():
                self._begin_break(None)

    # ------------------------------------------------------------ copilots

    def _load_transitions(self, episode_key: str) -> dict[str, np.ndarray]:
        with np.load(inside(self.pdir, Path("transitions") / f"{episode_key}.npz")) as z:
            return {k: z[k] for k in z.files}

    def _finetune(self, p: PendingFinetune) -> None:
        """Fine-tune ``p``'s copilot; a failure is recorded and the copilot goes on as it was."""
        cc = self._copilots[p.condition]
        try:
            fields = cc.finetune(p)
        except WriteFailed:  # not the fine-tune's fault: the session stops (_recording_failed)
            cc.discard()
            raise
        except Exception as e:
            log.exception("%s: fine-tune of %s failed", self.participant_id, p.episode_key)
            cc.discard()
            self.recorder.event(
                "error", where="finetune", message=_last_line(e), condition=p.condition,
                episode_key=p.episode_key,
                recovery=f"goes on with the last good checkpoint {cc.checkpoint.name} "
                f"(sha256 {cc.expected_sha256 or 'of the protocol checkpoint'})",
            )  # fmt: skip
            with self._lock:
                self._finetune_failed = True
            return
        self.recorder.event("finetune", **fields)
        with self._lock:
            self._finetune_failed = False

    # ------------------------------------------------------------ resume

    def _restore(self, events: list[dict]) -> PendingFinetune | None:
        """Set the state from a previous run's events; returns a fine-tune the crash cut off."""
        phase = _last_phase(events)
        if phase is None:  # first connection of a new participant
            first = Phase.DEVICE_CHECK if self.protocol.device is not None else Phase.CONSENT
            self._enter(first, "connect")
            return None
        self._started_wall = next(
            (float(e["t"]) for e in events if e.get("type") == "phase" and _is_time(e.get("t"))),
            self._started_wall,
        )
        self._abort_unfinished(events)
        self._restore_position(events)
        pending = None
        for cc in self._copilots.values():
            pending = cc.restore(events) or pending
        self._draft = draft_answers(events, self.survey_items)
        last = events[-1]
        if last.get("type") == "released" and last.get("phase") == Phase.BREAK:
            # Let go mid-break (``release``): the break limit counts the time away too.
            away = time.time() - last["t"] if _is_time(last.get("t")) else 0.0
            before = last.get("break_s")
            self._break_carried_s = max(0.0, away) + (before if _is_time(before) else 0.0)
        self._resume_phase(phase)
        return pending

    def _abort_unfinished(self, events: list[dict]) -> None:
        """Record every attempt the previous server started and never finished as aborted."""
        closed = {
            e["episode_key"] for e in events if e.get("type") in ("episode_end", "episode_aborted")
        }
        for e in events:
            if e.get("type") == "episode_start" and e["episode_key"] not in closed:
                fields = {k: e[k] for k in ("block", "condition", "label", "episode", "attempt")}
                self.recorder.event(
                    "episode_aborted", reason="server_restart", episode_key=e["episode_key"],
                    seed=e.get("seed"), copilot_sha256=e.get("copilot_sha256"), **fields,
                )  # fmt: skip
                self._restart_reason = "server_restart"

    def _restore_position(self, events: list[dict]) -> None:
        """The next episode of the plan, its attempt number and the outcomes so far."""
        ends = [e for e in events if e.get("type") == "episode_end"]
        starts = [e for e in events if e.get("type") == "episode_start"]
        done_slots = {(e["block"], e["episode"]) for e in ends}
        pos = 0
        while pos < len(self.plan) and (self.plan[pos].block, self.plan[pos].episode) in done_slots:
            pos += 1
        self._pos = pos
        if pos < len(self.plan):
            slot = self.plan[pos]
            tried = [
                e["attempt"]
                for e in starts
                if (e["block"], e["episode"]) == (slot.block, slot.episode)
            ]
            self._attempt = max(tried, default=0) + 1
        self._outcomes = [(e["block"], e.get("label"), e["outcome"]) for e in ends]
        self._end_times = [float(e["t"]) for e in ends if isinstance(e.get("t"), int | float)]
        self._last_outcome = ends[-1]["outcome"] if ends else None
        # The last attempt was cut off (here or by the previous server): the break says so.
        last = [e for e in events if e.get("type") in _EPISODE_EVENTS]
        if last and last[-1]["type"] == "episode_aborted":
            self._restart_reason = str(last[-1].get("reason"))
        if self._restart_reason is not None:
            self._last_outcome = None

    def _resume_phase(self, recorded: Phase) -> None:
        """Resume in the recorded phase; mid-game it is a break (or the survey after the last)."""
        self._phase = recorded
        phase = recorded
        if phase in (Phase.BREAK, Phase.PLAYING):
            phase = Phase.SURVEY if self._pos >= len(self.plan) else Phase.BREAK
        self.recorder.event(
            "resumed", phase=phase.value, recorded_phase=recorded.value, next_index=self._pos,
            attempt=self._attempt,
        )  # fmt: skip
        if phase != recorded:
            self._enter(phase, "resume")


_EPISODE_EVENTS = ("episode_start", "episode_end", "episode_aborted")


def _is_time(t: object) -> bool:
    return isinstance(t, int | float) and not isinstance(t, bool)


def _last_phase(events: list[dict]) -> Phase | None:
    phase = None
    for e in events:
        if e.get("type") == "phase":
            phase = Phase(e["phase"])
    return phase


def _last_line(e: BaseException) -> str:
    """The last line of ``e``'s traceback (``Type: message``), for the event log."""
    return traceback.format_exception_only(e)[-1].strip()


def _job_name(job: Callable[[], None]) -> str:
    name = getattr(job, "__name__", "?")
    code = getattr(job, "__code__", None)
    if name == "<lambda>" and code is not None and code.co_names:  # lambda: self._break_job(p)
        return code.co_names[-1]
    return name
