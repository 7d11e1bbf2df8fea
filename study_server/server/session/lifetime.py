"""How a ``Session`` lets go of its participant: whether it is ``busy``, how long no page has
followed it, ``release`` (``SessionRegistry``: ended, or unattended a while), ``close``, and the
experimenter's withdrawal, which ends it at the next moment the state machine allows.

``SessionLifetime`` is mixed into ``Session`` (``core.py``) and holds no state of its own: it
uses the session's lock, worker, recorder and store lock, and fires only through
``Session._fire``.
"""

from __future__ import annotations

import logging
import threading
import time

from study_server.event_log import Kind
from study_server.server.session.phases import ENDED, TRANSITIONS, Event, Phase
from study_server.server.storage import read_withdrawal
from study_server.writes import WriteFailed

log = logging.getLogger("study_server.server.session")


class SessionLifetime:
    """``Session``'s letting go (see the module docstring); mixed into it."""

    @property
    def busy(self) -> bool:
        """An episode in play, a fine-tune, or any worker job queued or running. A session
        stopped by a refused write mid-episode stays in PLAYING with nothing running."""
        with self._lock:
            if self._worker.pending > 0:
                return True
            return self._phase == Phase.PLAYING and not self.recording_stopped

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
                try:
                    self.recorder.event(
                        Kind.RELEASED, reason=reason, phase=self._phase.value, **extra,
                        last_seen=self._seen_for_log(),
                    )  # fmt: skip
                except WriteFailed as e:  # a full disk: let go all the same (the lock too)
                    log.warning("%s: released unrecorded: %s", self.participant_id, e)
        self.close()
        # A page may hold this object a while longer (and its threads' cycles wait for the
        # garbage collector): the big parts go now, the copilots' replay buffers first.
        self._runner.discard()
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
        self._worker.finish(timeout)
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
        self._worker.signal(done.set)
        return done.wait(timeout)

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
            self.recorder.event(Kind.WITHDRAWN, reason=marker.get("reason", ""), by="experimenter")
            self._ready, self._training = False, False
            self._fire(Event.WITHDRAW)
            # Nothing more will be recorded: let go of the participant now (a deletion waits for
            # it), after any job already queued.
            self._submit("_release", self._release)
            return True

    def _release(self) -> None:
        self.recorder.close()
        self._session_lock.release()
