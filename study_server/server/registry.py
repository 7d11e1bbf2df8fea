"""``SessionRegistry``: a participant's token -> their one live ``Session``.

A reload of the page (or a second tab) gets the same ``Session`` object back, so there is only
ever one game loop and one recorder per participant. A fresh server process has no live sessions:
the first ``get`` rebuilds the participant's ``Session`` from disk (``Session`` reads
``events.jsonl`` and resumes where the participant was; see ``session.py``).

A study of hundreds runs in flat memory: a session (its copilots, replay buffers, worker and
recorder threads: about 110 MB and two threads) is released ``ENDED_GRACE_S`` after it has ended
(done, withdrawn, abandoned, timed out) or once no page has followed it for ``release_after_s``,
and never while ``busy`` (an episode in play, a fine-tune, any job of its worker), so nothing
is lost; the next ``get`` rebuilds it from disk as after a restart. One thread
(``session-release``) looks once a second. A session a refused write stopped (a full disk) is
released as ``recovered`` as soon as its folder takes writes again (``Session.write_problem``),
and its page follows the session built again from its log: the participant goes on where the
recording stopped, with no restart and nothing recorded lost.

A participant let go unfinished (released mid-break, or left so by a server that stopped) whose
page never comes back would otherwise stay unfinished in the log for ever: nothing live checks
their limits. The registry keeps them as dormant (``watch_unfinished`` finds those of earlier
runs, ``serve`` calls it at start) and reads a dormant log every ``DORMANT_CHECK_S``; once
``store.assignment_status`` calls them idle (``idle.idle_past_limits``: a live session would
have ended them), it builds their session,
which resumes, finds the limit passed and records them as abandoned with the whole break's
length or as timed out with the session's (as it would have live), and is let go as ended.
"""

from __future__ import annotations

import gc
import logging
import sys
import threading
import time
from collections.abc import Callable

import torch

from study_server.copilot import native
from study_server.server.bonus_pool import BonusPool
from study_server.server.game_loop import Clock, KeySource, RealClock
from study_server.server.participant_folder import (
    ParticipantAbandoned,
    ParticipantScreenedOut,
    ParticipantTimedOut,
    ParticipantWithdrawn,
    check_event_log,
)
from study_server.server.protocol import Protocol, ProtocolError, load_protocol
from study_server.server.session import ENDED, Phase, Session
from study_server.server.storage import NOT_IN_PROGRESS, ParticipantRecord, ParticipantStore

log = logging.getLogger(__name__)

SWITCH_INTERVAL_S = 0.001
# A page gone this long (closed, or its connection lost and not back) lets its session go.
RELEASE_AFTER_S = 120.0
# An ended session stays this long before it is let go, so its page's last records (the
# completion redirect, the page's detach) still reach its log.
ENDED_GRACE_S = 5.0
_RELEASE_POLL_S = 1.0
# Longest a page opening a link waits for ``gc.freeze`` (``freeze_gc_when_warm``).
FREEZE_WAIT_S = 60.0
WARM_UP_IMPORTS_S = 30.0  # the longest close_all waits for the warm-up's imports
RECOVER_FIRST_S = 1.0  # a session a refused write stopped is checked again after this, then x2
RECOVER_MAX_S = 600.0
DORMANT_CHECK_S = 10.0  # how often a dormant participant's log is read (see the docstring)


class SessionRegistry:
    """Live sessions of one server process, by participant id; thread-safe."""

    def __init__(
        self,
        store: ParticipantStore,
        protocol: Protocol,
        *,
        clock_factory: Callable[[], Clock] = RealClock,
        lock_sha256: str | None = None,
        release_after_s: float | None = RELEASE_AFTER_S,
        on_release: Callable[[str, Session, str], None] | None = None,
        bonus_pool: BonusPool | None = None,
    ):
        self.store = store
        self.protocol = protocol
        self.clock_factory = clock_factory
        # The pre-registration lock ``protocol`` was checked against (experimenter/lock.py), if
        # any: recorded by every session that runs ``protocol`` itself.
        self.lock_sha256 = lock_sha256
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()
        # None: only ended sessions are released. ``on_release(participant_id, session, why)``
        # is called just before a session is released (the web app lets go of a page showing
        # it, or, ``why == "recovered"``, attaches it to the session built again).
        self.release_after_s = release_after_s
        self.on_release = on_release
        # Every session's deferred bonuses go to this child process (serve's; None: each
        # session's own worker thread settles them).
        self.bonus_pool = bonus_pool
        self._touched: dict[str, float] = {}  # participant id -> last get (monotonic)
        self._ended_at: dict[str, float] = {}  # participant id -> first seen ended (monotonic)
        # participant id -> first seen stopped by a refused write (monotonic); how often this
        # process built them again after one (each time it waits twice as long: RECOVER_FIRST_S).
        self._stopped_at: dict[str, float] = {}
        self._recovered: dict[str, int] = {}
        self._releasing: dict[str, threading.Event] = {}  # set once that session is closed
        self._closing = threading.Event()
        self._releaser: threading.Thread | None = None  # started with the first session
        # Unfinished participants with no live session -> when to read their log next
        # (monotonic); woken ones are not woken again by this process (no release loop).
        self._dormant: dict[str, float] = {}
        self._woken: set[str] = set()
        self._copies: dict[str, Protocol] = {}  # participant id -> their older protocol's copy
        # Acting is one 129-input forward and fine-tuning batch-32 updates: intra-op threads only
        # add synchronisation, and the cores are shared by every session's loop.
        torch.set_num_threads(1)
        # Every torch op releases and re-takes the GIL; with another session's fine-tune (pure
        # Python between ops) holding it, a game loop waits up to the switch interval each time.
        # 1 ms instead of the default 5 ms keeps the loops on their 20 ms deadlines.
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        # The first torch optimizer of a process imports torch._dynamo (3-5 s here): pay it now,
        # in the background, not when a participant's first copilot block is being prepared.
        self._imported = threading.Event()  # the warm-up's imports are done (not the build)
        self._warmed_up = threading.Event()
        threading.Thread(target=self._warm_up, name="torch-warm-up", daemon=True).start()
        # Set while no freeze is due (``freeze_gc_when_warm``): a new session waits for it.
        self._gc_settled = threading.Event()
        self._gc_settled.set()

    def _warm_up(self) -> None:
        try:
            torch.optim.Adam([torch.zeros(1, requires_grad=True)], foreach=True)
            self._imported.set()
            # The learner's C++ pass: built once per machine (~80 s of one core), or loaded.
            native.load()
        finally:
            self._imported.set()
            self._warmed_up.set()

    def freeze_gc_when_warm(self) -> None:
        """Once the imports are done (the warm-up's too, not the C++ pass's first build), move
        every object then alive out of the cyclic garbage collector's reach (``gc.freeze``), in
        the background.

        Serving calls it. Without it, each full collection walked all of torch's, viser's and
        the rest's objects and held the GIL for 285-333 ms, about once in each 30 s of play,
        during which every participant's game stood still (8 participants in one process,
        ``bench --sections load``); frozen, it took 13-24 ms. Frozen objects are still freed by
        their reference counts; only cycles among them would stay, so no session may exist when
        it runs (a session's cycles would then outlive its release): a page that opens a link
        before it has run waits for it (``FREEZE_WAIT_S`` at most; the imports take 3-5 s).
        Pages connect as soon as the port answers, so without that wait the freeze was skipped
        whenever participants were waiting for a (re)started server, and the full collections
        came back.
        """
        self._gc_settled.clear()

        def freeze() -> None:
            try:
                self._imported.wait()
                with self._lock:
                    if self._sessions:  # one waited longer than FREEZE_WAIT_S
                        log.info("gc.freeze skipped: a session started before the imports ended")
                        return
                    gc.freeze()
                log.info(
                    "gc.freeze: %d objects out of the collector's reach", gc.get_freeze_count()
                )
            finally:
                self._gc_settled.set()

        threading.Thread(target=freeze, name="gc-freeze", daemon=True).start()

    def get(self, token: str, *, keys: KeySource | None = None) -> Session | None:
        """The participant's live Session (built or resumed on first use); None: unknown token.
        Raises ``ParticipantWithdrawn`` for a withdrawn participant, ``EventLogMissing`` for one
        whose event log is gone while their recordings are not (nothing is overwritten).

        ``keys`` is used only when the Session is built here (bots pass ``PilotKeys``); a browser
        session reads ``LatestKeys`` fed by ``Session.set_keys``.
        """
        record = self.store.by_token(token)
        if record is None:
            return None
        with self._lock:
            self._woken.discard(record.id)  # back in person: dormant again if let go again
        return self.session_for(record, keys=keys)

    def session_for(self, record: ParticipantRecord, *, keys: KeySource | None = None) -> Session:
        """The live Session of ``record``; raises ``ParticipantWithdrawn`` for a withdrawn one,
        ``ParticipantAbandoned`` for one whose session was abandoned (``ParticipantTimedOut``,
        a subclass, for one past the maximum time), ``ParticipantScreenedOut``
        for one the device check screened out.

        A withdrawn participant's live session is forgotten once it has ended by itself (it ends
        an episode in play first, so it is never closed from here mid-episode)."""
        with self._lock:
            live = self._sessions.get(record.id)
        if self.store.withdrawal(record.id) is not None:
            if live is not None and live.view().phase in ENDED:
                self.drop(record.id)
            raise ParticipantWithdrawn(f"{record.id} has withdrawn")
        if live is not None and live.view().phase == Phase.TIMED_OUT:
            self.drop(record.id)
            raise ParticipantTimedOut(f"{record.id}'s session timed out")
        if live is not None and live.view().phase == Phase.ABANDONED:
            self.drop(record.id)  # it has let go of the participant; nothing more is recorded
            raise ParticipantAbandoned(f"{record.id}'s session was abandoned")
        if live is not None and live.view().phase == Phase.SCREENED_OUT:
            self.drop(record.id)
            raise ParticipantScreenedOut(f"{record.id} was screened out by the device check")
        with self._lock:
            releasing = self._releasing.get(record.id)
        if releasing is not None:  # it holds the participant's lock until it is closed
            releasing.wait(60.0)
        if live is None:  # a new session is built after the freeze, never before it
            self._gc_settled.wait(FREEZE_WAIT_S)
        with self._lock:
            self._touched[record.id] = time.monotonic()
            self._dormant.pop(record.id, None)
            session = self._sessions.get(record.id)
            if session is None:
                check_event_log(self.store.dir(record.id))  # raises EventLogMissing
                protocol = self._protocol_of(record)
                session = Session(
                    self.store.dir(record.id),
                    record,
                    protocol,
                    clock=self.clock_factory(),
                    keys=keys,
                    # A participant going on with an older protocol's copy is not under the lock.
                    lock_sha256=self.lock_sha256 if protocol is self.protocol else None,
                    bonus_pool=self.bonus_pool,
                )
                self._sessions[record.id] = session
                self._start_releaser()
            return session

    def _start_releaser(self) -> None:
        """The release thread, if it is not running (call with ``_lock`` held)."""
        if self._releaser is None or not self._releaser.is_alive():
            self._closing.clear()
            self._releaser = threading.Thread(
                target=self._release_loop, name="session-release", daemon=True
            )
            self._releaser.start()

    def watch_unfinished(self) -> int:
        """Every participant on disk with no live session whose log says they started and did
        not finish becomes dormant (checked against the limits from now on); returns how many."""
        found = 0
        for record in self.store.list():
            try:
                status = self.store.status(record.id)
            except Exception:  # an unreadable log: verify reports it, nothing to wake here
                continue
            if status != "new" and status not in NOT_IN_PROGRESS:
                with self._lock:
                    if record.id not in self._sessions:
                        self._dormant.setdefault(record.id, 0.0)
                        found += 1
        if found:
            with self._lock:
                self._start_releaser()
        return found

    def wake_past_limits(self, now: float | None = None) -> list[str]:
        """Build the session of each dormant participant whose log is past the protocol's
        limits (it records them as abandoned or timed out itself); returns their ids."""
        now = time.monotonic() if now is None else now
        with self._lock:
            due = [pid for pid, at in self._dormant.items() if at <= now]
            for pid in due:
                self._dormant[pid] = now + DORMANT_CHECK_S
        woken = []
        for pid in due:
            try:
                record = self.store.load(pid)
                status = None if record is None else (
                    self.store.assignment_status(pid, self._protocol_of(record))
                )  # fmt: skip
            except Exception as e:  # one line, then left alone (its link still opens as ever)
                log.warning("%s: could not check the limits of a participant away: %s", pid, e)
                status = None
            if status != "idle":  # still within the limits, or ended (withdrawn, ...) meanwhile
                if status is None or status in NOT_IN_PROGRESS:
                    with self._lock:
                        self._dormant.pop(pid, None)
                continue
            with self._lock:
                self._dormant.pop(pid, None)
                self._woken.add(pid)
            try:
                if self.session_for(record).end_if_over_limits():
                    log.info("%s: away past the protocol's limits: recorded as ended", pid)
                woken.append(pid)
            except Exception:  # abandoned or withdrawn meanwhile, a missing log: nothing to end
                log.exception("%s: could not wake the session of a participant away", pid)
        return woken

    def _protocol_of(self, record: ParticipantRecord) -> Protocol:
        """The protocol the participant was created under: a participant whose study changed
        protocol since (another file or an edit) goes on with the exact copy beside their data."""
        if record.protocol_sha256 == self.protocol.sha256:
            return self.protocol
        # Not self._lock: session_for calls this holding it.
        known = self._copies.get(record.id)
        if known is not None and known.sha256 == record.protocol_sha256:
            return known  # loaded and checked once (a session rebuilt, a dormant log read)
        copy = self.store.dir(record.id) / "protocol.toml"
        log.warning(
            "%s was created under protocol %s (%s), not %s: using %s",
            record.id, record.protocol_name, record.protocol_sha256[:12], self.protocol.name, copy,
        )  # fmt: skip
        protocol = load_protocol(
            copy, root=self.protocol.root, allow_outside=self.protocol.allow_outside
        )
        if protocol.sha256 != record.protocol_sha256:
            raise ProtocolError(f"{copy}: sha256 does not match participant.json")
        self._copies[record.id] = protocol  # one dict store: atomic under the GIL
        return protocol

    def live(self) -> list[Session]:
        with self._lock:
            return list(self._sessions.values())

    def drop(self, participant_id: str) -> None:
        """Close and forget one session (the next ``get`` rebuilds it from disk)."""
        with self._lock:
            session = self._sessions.pop(participant_id, None)
            self._touched.pop(participant_id, None)
            self._ended_at.pop(participant_id, None)
            self._stopped_at.pop(participant_id, None)
        if session is not None:
            session.close()

    def release_due(self) -> list[str]:
        """Release every session that has ended or has had no page for ``release_after_s``
        (none that is ``busy``); returns their participant ids."""
        now = time.monotonic()
        with self._lock:
            due = [
                (pid, s, why)
                for pid, s in self._sessions.items()
                if (why := self._release_reason(pid, s, now))
            ]
            for pid, _, _ in due:
                del self._sessions[pid]
                self._touched.pop(pid, None)
                self._ended_at.pop(pid, None)
                self._stopped_at.pop(pid, None)
                self._releasing[pid] = threading.Event()
        for pid, session, why in due:
            try:
                if self.on_release is not None:
                    self.on_release(pid, session, why)
                session.release(why)
                log.info("%s: session released (%s)", pid, why)
                if why == "recovered":
                    log.warning("%s: the disk takes writes again: the session goes on", pid)
                if why == "unattended" and pid not in self._woken:
                    with self._lock:
                        self._dormant.setdefault(pid, now + DORMANT_CHECK_S)
            except Exception:  # the next get rebuilds it from disk all the same
                log.exception("%s: release failed", pid)
            finally:
                with self._lock:
                    self._releasing.pop(pid).set()
        return [pid for pid, _, _ in due]

    def _release_reason(self, pid: str, session: Session, now: float) -> str | None:
        if session.busy:
            return None
        if session.view().phase in (Phase.DONE, *ENDED):
            ended = self._ended_at.setdefault(pid, now)
            return "ended" if now - ended >= ENDED_GRACE_S else None
        if session.recording_stopped:
            # A disk that takes the check's write but still refuses the session's (a folder of
            # theirs unwritable) would otherwise rebuild it every second: each time waits twice
            # as long, up to RECOVER_MAX_S.
            since = self._stopped_at.setdefault(pid, now)
            wait = min(RECOVER_MAX_S, RECOVER_FIRST_S * 2 ** self._recovered.get(pid, 0))
            if now - since >= wait and session.write_problem() is None:
                self._recovered[pid] = self._recovered.get(pid, 0) + 1
                return "recovered"  # its page follows the session built again (``on_release``)
        since_get_s = now - self._touched.get(pid, now)
        after = self.release_after_s
        if after is not None and min(session.unattended_s(), since_get_s) >= after:
            return "unattended"
        return None

    def _release_loop(self) -> None:
        while not self._closing.wait(_RELEASE_POLL_S):
            try:
                self.release_due()
                self.wake_past_limits()
            except Exception:  # never stop releasing because of one bad pass
                log.exception("session release pass failed")

    def close_all(self) -> None:
        self._closing.set()
        releaser = self._releaser
        if releaser is not None and releaser is not threading.current_thread():
            releaser.join()
        with self._lock:
            sessions, self._sessions = list(self._sessions.values()), {}
        for s in sessions:
            s.close()
        # A process that exits right after a close at its start would tear the warm-up's daemon
        # thread down mid-import, which prints a traceback (not the C++ build: that is waited for
        # nowhere).
        self._imported.wait(WARM_UP_IMPORTS_S)
