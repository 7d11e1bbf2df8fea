"""``Session``: one participant's session, its public calls, and what it does on each.

The package docstring (``session/__init__.py``) describes the study as a session runs it. Here:
the one re-entrant lock that guards the state, the listeners (view events are emitted under the
lock so they arrive in order; frames from the worker without it) and firing transitions. How it
lets go (``busy``, ``release``, ``close``, a withdrawal) is ``lifetime.SessionLifetime``; what
it does on its worker (``worker.Worker``, named jobs) is ``jobs.SessionJobs``; episodes and
fine-tunes are the runner's (``episode.EpisodeRunner``), which returns what happened.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path

from study_server.event_log import Kind
from study_server.provenance import code_version
from study_server.server.aborts import abort_rank
from study_server.server.bonus_pool import BonusPool
from study_server.server.game_loop import Clock, Frame, KeySource, LatestKeys, RealClock
from study_server.server.page_quality import PageQuality
from study_server.server.participant_folder import (
    ParticipantAbandoned,
    ParticipantScreenedOut,
    ParticipantTimedOut,
    ParticipantWithdrawn,
)
from study_server.server.plan import Slot, episode_plan
from study_server.server.protocol import Protocol
from study_server.server.recorder import Recorder, read_events
from study_server.server.session.episode import EpisodeRunner, Prepared
from study_server.server.session.jobs import SessionJobs
from study_server.server.session.lifetime import SessionLifetime
from study_server.server.session.phases import TRANSITIONS, Event, Phase
from study_server.server.session.reading import last_phase
from study_server.server.session.texts import FAULT_TEXT
from study_server.server.session.view import SessionView, Terrain, session_view
from study_server.server.session.worker import Worker
from study_server.server.storage import ParticipantRecord, SessionLock, read_withdrawal
from study_server.server.survey import check_answer, check_answers, write_survey
from study_server.writes import WriteFailed

log = logging.getLogger("study_server.server.session")


class Session(SessionLifetime, SessionJobs):
    """One participant, from consent to done. See the package docstring."""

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
        self.error: BaseException | None = None  # set when a worker job failed
        self.bonus_pool = bonus_pool
        self.quality = PageQuality()  # what the page measures during each episode (web layer)

        self._lock = threading.RLock()
        self._listeners: list[Callable[[str, object], None]] = []
        self._stop = threading.Event()
        self._phase = Phase.CONSENT
        self._pos = 0  # plan index of the next (BREAK) or current (PLAYING) episode
        self._attempt = 1
        self._last_outcome: str | None = None
        self._training = False
        self._loading = False  # BREAK: the next episode's copilot is loading (see _break_job)
        self._ready = False  # BREAK: next episode prepared, fine-tune done, pause elapsed
        self._prepared: Prepared | None = None
        self._terrain: Terrain | None = None
        self._outcomes: list[tuple[int, str | None, str]] = []  # (block, label, outcome)
        self._end_times: list[float] = []  # wall time of each episode's end (the pace, progress)
        self._draft: dict[str, int] = {}  # SURVEY: the answers given so far (survey_answer events)
        self._fault: str | None = None  # what failed (a job, the disk); the page says _fault_text
        self._fault_text = FAULT_TEXT  # ... RECORDING_FAILED_TEXT when the disk refused a write
        self._finetune_failed = False  # the last fine-tune failed; the BREAK page says so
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
        self._unattended_since: float | None = time.monotonic()  # no listener since (``release``)
        self._break_carried_s = 0.0  # the break's length before a ``release`` (``_restore``)

        marker = read_withdrawal(self.pdir)
        if marker is not None and marker.get("data_deleted"):
            raise ParticipantWithdrawn(f"{record.id} withdrew and their data was deleted")
        with ExitStack() as undo:  # on any failure below, what was acquired is let go again
            self._session_lock = SessionLock(self.pdir)  # one live session per participant
            undo.callback(self._session_lock.release)
            events = read_events(self.pdir)  # before the recorder appends anything
            if last_phase(events) == Phase.TIMED_OUT:
                raise ParticipantTimedOut(f"{record.id}'s session timed out")
            if last_phase(events) == Phase.ABANDONED:
                raise ParticipantAbandoned(f"{record.id}'s session was abandoned")
            if last_phase(events) == Phase.SCREENED_OUT:
                raise ParticipantScreenedOut(f"{record.id} was screened out by the device check")
            self.recorder = Recorder(self.pdir, record, protocol)
            undo.callback(self.recorder.close)
            # The server that runs this session, which may be newer than the one that created
            # the participant (participant.json's code_version).
            self.recorder.event(
                Kind.SESSION_OPEN, code_version=code_version(), lock_sha256=lock_sha256
            )
            self._runner = EpisodeRunner(
                self.pdir, record, protocol, self.recorder, clock=self.clock, keys=self.keys,
                quality=self.quality, bonus_pool=bonus_pool, on_frame=self._emit_frame,
            )  # fmt: skip
            self._copilots = self._runner.copilots
            self._worker = Worker(
                f"session-{record.id}", self._lock, self._stop, on_idle=self._idle_checks,
                on_write_failed=self._recording_failed, on_failed=self._job_failed,
            )  # fmt: skip
            pending = self._restore(events)  # WriteFailed: no session (the page says why)
            undo.pop_all()
        self._worker.start()
        if self._withdraw_if_marked():
            return
        if self._phase == Phase.BREAK:
            self._begin_break(pending)
        elif pending is not None:  # died after the last episode, before its fine-tune
            self._submit("_finetune", lambda: self._finetune(pending))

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
            self.recorder.event(Kind.DEVICE_CHECK, **result)
            if result.get("passed"):
                return self._fire(Event.PASS_DEVICE_CHECK)
            self._fire(Event.SCREEN_OUT)
            self._submit("_release", self._release)  # nothing more is recorded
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
                or self._loading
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
            self._submit("_play", self._play)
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
            self._submit("_pause_job", lambda b=self._break_id: self._pause_job(b))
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
            if old is not None and abort_rank(reason) <= abort_rank(old):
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
                self.recorder.event(Kind.SURVEY_ANSWER, item=item, value=value)
            except WriteFailed as e:
                self._recording_failed(e, "answer_survey")
                return False
            self._draft[item] = value
            return True

    def submit_survey(self, answers: dict[str, int]) -> bool:
        """SURVEY -> DONE with every item answered (survey.json, then the ``survey`` event, then
        the phase: a participant whose survey is on disk has finished, whatever the page does
        next); raises SurveyError naming what is wrong."""
        with self._lock:
            if self._phase != Phase.SURVEY:
                log.debug("%s: survey ignored in %s", self.participant_id, self._phase)
                return False
            clean = check_answers(self.survey_items, answers)
            try:
                write_survey(self.pdir, self.protocol, self.record, clean, self.survey_items)
                self.recorder.event(Kind.SURVEY, answers=clean)
            except WriteFailed as e:
                self._recording_failed(e, "submit_survey")
                return False
            return self._fire(Event.SUBMIT_SURVEY)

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
            Kind.PHASE, phase=phase.value, prev=prev.value, by=by, last_seen=self._seen_for_log()
        )
        self._phase = phase
        if phase not in (Phase.BREAK, Phase.PLAYING):
            self._terrain = None
        self._emit_view()

    def _slot(self) -> Slot | None:
        return self.plan[self._pos] if self._pos < len(self.plan) else None

    def _view_locked(self) -> SessionView:
        return session_view(
            participant_id=self.participant_id, phase=self._phase, plan=self.plan, pos=self._pos,
            n_blocks=len(self.record.order), protocol_texts=self.protocol.texts,
            pause_s=self.protocol.pause_s, survey_items=self.survey_items, draft=self._draft,
            outcomes=self._outcomes, end_times=self._end_times, last_outcome=self._last_outcome,
            training=self._training, ready=self._ready, loading=self._loading,
            fault_text=self._fault_text if self._fault is not None else None,
            break_id=self._break_id, shown=self._shown_at is not None,
            restart_reason=self._restart_reason, finetune_failed=self._finetune_failed,
            break_left_s=self.protocol.max_break_s - (self.clock.now() - self._break_since),
            max_break_s=self.protocol.max_break_s,
        )  # fmt: skip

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
