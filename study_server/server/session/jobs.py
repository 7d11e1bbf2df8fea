"""What a ``Session`` does on its worker thread and between calls: breaks, episodes and their
fine-tunes (through the runner, ``episode.EpisodeRunner``, which returns what happened), the
protocol's limits and the heartbeat, failures, and resume from the log (``reading.read_log``).

``SessionJobs`` is one half of ``Session`` (``core.py`` is the other: public calls, the lock,
listeners, firing); it holds no state of its own and fires transitions only through
``Session._fire``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from study_server.event_log import Kind
from study_server.server.aborts import ABORT_RANK, abort_rank
from study_server.server.condition_copilot import PendingFinetune
from study_server.server.game_loop import EpisodeResult
from study_server.server.session import limits  # HEARTBEAT_S read at each use (tests shorten it)
from study_server.server.session.episode import Aborted, FinetuneFailed, last_line
from study_server.server.session.phases import ENDED, TRANSITIONS, Event, Phase
from study_server.server.session.reading import cut_reason, read_log
from study_server.server.session.texts import RECORDING_FAILED_TEXT
from study_server.server.survey import draft_answers
from study_server.writes import WriteFailed, free_bytes, write_problem

log = logging.getLogger("study_server.server.session")

ABORT_SETTLE_S = 0.25  # how long a "hidden" / "blurred" abort waits for a page-gone reason


class SessionJobs:
    """The worker's side of ``Session`` (see the module docstring); mixed into it."""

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
            and time.monotonic() - self._heartbeat_at >= limits.HEARTBEAT_S
        ):
            self._heartbeat_at = time.monotonic()
            with self._lock:
                if self._phase not in ENDED:
                    self.recorder.event(Kind.HEARTBEAT, last_seen=self._seen_for_log())

    def end_if_over_limits(self) -> bool:
        """End the session now if it is past the protocol's limits (the worker checks once a
        second while idle; the registry asks at once when it wakes a session for this); True if
        it is."""
        return self._abandon_if_over()

    def _abandon_if_over(self) -> bool:
        """End the session as ABANDONED past ``max_break_s``, as TIMED_OUT past
        ``max_session_s`` (the study's maximum time); True if so."""
        with self._lock:
            if (self._phase, Event.ABANDON) not in TRANSITIONS:
                return False
            p = self.protocol
            session_s = time.time() - self._started_wall
            break_s = self.clock.now() - self._break_since if self._phase == Phase.BREAK else 0.0
            passed = limits.limit_passed(p.max_break_s, p.max_session_s, break_s, session_s)
            if passed is None:
                return False
            reason, limit, took = passed
            kind, event = (
                (Kind.TIMED_OUT, Event.TIME_OUT)
                if reason == "session_limit"
                else (Kind.ABANDONED, Event.ABANDON)
            )
            self.recorder.event(
                kind, reason=reason, limit_s=limit, elapsed_s=round(took, 1),
                phase=self._phase.value, last_seen=self._seen_for_log(),
            )  # fmt: skip
            log.info("%s: %s (%s: %.0f s > %.0f s)", self.participant_id, kind, reason, took, limit)
            self._ready, self._training = False, False
            self._fire(event)
            self._submit("_release", self._release)  # nothing more is recorded: let go
            return True

    # ------------------------------------------------------------ worker jobs

    def _submit(self, name: str, job: Callable[[], None]) -> None:
        self._worker.submit(name, job)

    def _job_failed(self, e: Exception, where: str) -> None:
        """A job raised: recorded (the data so far is safe on disk); the page says the session
        cannot go on (``SessionView.failed``)."""
        log.error("%s: worker job %s failed", self.participant_id, where, exc_info=e)
        self.error = e
        self.recorder.event(Kind.ERROR, where=where, message=last_line(e))
        with self._lock:
            self._fault = last_line(e)
            self._emit_view()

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
                    Kind.RECORDING_FAILED, where=where, message=str(e), free_mb=free_mb
                )
            except (OSError, ValueError) as again:  # the log is refused too: the page still says
                log.error("%s: recording_failed not recorded: %s", self.participant_id, again)
            self._emit_view()

    @property
    def recording_stopped(self) -> bool:
        """The disk refused a write: nothing more is recorded or played (``_recording_failed``)."""
        return self._fault is not None and self._fault_text == RECORDING_FAILED_TEXT

    def write_problem(self) -> str | None:
        """Why the participant's folder would refuse the next recordings (``writes``
        ``write_problem``: under the protocol's ``min_free_mb``, or a real write refused), or
        None. The registry asks a session stopped by a refused write, and once the answer is
        None builds it again from its log, which goes on where the recording stopped."""
        return write_problem(self.pdir, self.protocol.min_free_mb)

    # ------------------------------------------------------------ breaks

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
        self._submit("_break_job", lambda: self._break_job(pending))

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
        # A copilot not in memory yet is loaded now: weights, replay, and its learner, which
        # waits for the C++ pass while the server's warm-up still builds it (~80 s the first
        # time on a machine). The page and the monitor say so meanwhile (issue 27).
        loading = slot.condition is not None and not self._copilots[slot.condition].loaded
        if loading:
            with self._lock:
                self._loading = True
                self._emit_view()
        try:
            prep = self._runner.prepare(slot, attempt)
        finally:
            if loading:
                with self._lock:
                    self._loading = False
        with self._lock:
            self._prepared = prep
            self._terrain = prep.terrain
            if loading:
                self._emit_view()
        self._emit("terrain", prep.terrain)
        self._emit_frame(self._runner.start_frame(prep))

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

    # ------------------------------------------------------------ episodes

    @property
    def loop_stats(self) -> list[EpisodeResult]:
        """The last episodes' timing (the bench reads it)."""
        return self._runner.loop_stats

    def _play(self) -> None:
        prep = self._prepared
        assert prep is not None, "press_start without a prepared episode"
        result = self._runner.play(prep, self._begin_attempt, self._seen_for_log)
        if isinstance(result, Aborted):
            self._aborted(result)
            return
        with self._lock:
            self._outcomes.append((result.slot.block, result.slot.label, result.outcome))
            self._end_times.append(time.time())
            self._last_outcome = result.outcome
            self._pos += 1
            self._attempt = 1
            self._prepared = None
            pending = result.pending
            self._training, self._ready = pending is not None, False  # the BREAK view's flags
            last = self._pos >= len(self.plan)
            self._fire(Event.LAST_EPISODE_END if last else Event.EPISODE_END)
            if not last and not self._withdraw_if_marked():
                self._begin_break(pending)
        if last and pending is not None:
            self._finetune(pending)  # keeps the record complete: one checkpoint per episode
            with self._lock:
                self._training = False

    def _begin_attempt(self) -> tuple[threading.Event, dict]:
        """The attempt starts: its stop event (a close() from now on stops it) and the break's
        timing for its episode_start."""
        with self._lock:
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
        return stop, timing

    def _aborted(self, a: Aborted) -> None:
        """An attempt stopped before its end: recorded with the most telling reason the page
        gives within ``ABORT_SETTLE_S``; unless the session is closing, a break, then the same
        planned episode again as attempt + 1 (same seeds)."""
        with self._lock:
            reason = self._abort_reason or "closed"
            self._abort_changed.clear()
        while abort_rank(reason) < ABORT_RANK["detached"] and self._abort_changed.wait(
            ABORT_SETTLE_S
        ):
            with self._lock:
                reason = self._abort_reason or "closed"
                self._abort_changed.clear()
        self._runner.record_aborted(a, reason, self._seen_for_log())
        if reason == "closed":
            return  # the next session replays it (``reading.read_log``)
        with self._lock:
            self._attempt = a.prep.attempt + 1
            self._prepared = None
            self._restart_reason = reason
            self._last_outcome = None
            self._fire(Event.ABORT_EPISODE)
            if not self._withdraw_if_marked():
                self._begin_break(None)

    def _finetune(self, p: PendingFinetune) -> None:
        failed = isinstance(self._runner.finetune(p), FinetuneFailed)
        with self._lock:
            self._finetune_failed = failed

    # ------------------------------------------------------------ resume

    def _restore(self, events: list[dict]) -> PendingFinetune | None:
        """Set the state from a previous run's events; returns a fine-tune the crash cut off."""
        state = read_log(events, self.plan, time.time())
        if state.phase is None:  # first connection of a new participant
            first = Phase.DEVICE_CHECK if self.protocol.device is not None else Phase.CONSENT
            self._enter(first, "connect")
            return None
        if state.started_wall is not None:
            self._started_wall = state.started_wall
        for start in state.unfinished:  # the previous server died mid-episode
            self._runner.record_unfinished(start, cut_reason(events, start))
        self._pos, self._attempt = state.pos, state.attempt
        # A log cut short (or restored from an older backup) may no longer end an attempt whose
        # files are on disk: the replay takes the next free number, never those files' key.
        while self._pos < len(self.plan) and self._runner.recorded(
            self.plan[self._pos].key(self._attempt)
        ):
            self._attempt += 1
        self._outcomes, self._end_times = list(state.outcomes), list(state.end_times)
        self._last_outcome, self._restart_reason = state.last_outcome, state.restart_reason
        pending = None
        for cc in self._copilots.values():
            pending = cc.restore(events) or pending
        self._draft = draft_answers(events, self.survey_items)
        self._break_carried_s = state.carried_break_s
        # Resume in the recorded phase; mid-game it is a break (or the survey after the last).
        self._phase = state.phase
        phase = state.resumed_phase
        self.recorder.event(
            Kind.RESUMED, phase=phase.value, recorded_phase=state.phase.value, next_index=self._pos,
            attempt=self._attempt,
        )  # fmt: skip
        if phase != state.phase:
            self._enter(phase, "resume")
        return pending
