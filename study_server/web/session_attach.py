"""How a participant's page finds its session: ``SessionAttach``, mixed into ``ClientApp``.

A page arrives with a link code (``?p=<token>``, or one typed on the access-code page) or through
the study's open link (``?study=...``, ``server/open_link.py``); the session it names is found
in the registry (or built from disk) and the page follows it. A participant who may not have one
(withdrawn, abandoned, screened out, busy in another process, a log that is gone, a disk that
refuses the log) gets the page that says so (``NO_SESSION_PAGES``); a refused write is tried
again by the page's worker until it opens. Wrong codes are counted by the gate.

The mixin's contract: the class it is mixed into has ``app`` (``StudyApp``), ``client``,
``pages``, ``bridge``, ``session``, ``token``, ``_retry``, ``_hello_info``, ``_unsubscribe``, the
page's ``_phase`` / ``_confirming`` / ``_shown``, and ``_record``, ``_listener``, ``_terrain``,
``_show`` and ``_stop_page``: ``ClientApp`` (``web/client.py``).
"""

from __future__ import annotations

import logging
import time
from typing import Any

from study_server.server.participant_folder import (
    EventLogMissing,
    ParticipantAbandoned,
    ParticipantBusy,
    ParticipantScreenedOut,
    ParticipantTimedOut,
    ParticipantWithdrawn,
)
from study_server.server.session import Session
from study_server.server.storage import PID_RE
from study_server.web import recruit
from study_server.web.gate_rules import is_loopback
from study_server.writes import WriteFailed

log = logging.getLogger("study_server.web.client")  # one logger for a page's lines

RETRY_ATTACH_S = 2.0  # a session the disk refused to open is tried again this often

# Why a page gets no session -> the page that says so, and whether it is an error line for the
# experimenter: another process records this participant (busy), their log is gone and their
# recordings would be overwritten, the disk refuses their log (full?). Nothing is recorded for
# a withdrawn, abandoned or timed-out participant: the page says why (ParticipantTimedOut is a
# ParticipantAbandoned: it comes first).
NO_SESSION_PAGES: tuple[tuple[type[Exception], str, bool], ...] = (
    (ParticipantScreenedOut, "show_screened_out", False),
    (ParticipantWithdrawn, "show_withdrawn", False),
    (ParticipantTimedOut, "show_timed_out", False),
    (ParticipantAbandoned, "show_abandoned", False),
    (ParticipantBusy, "show_unavailable", True),
    (EventLogMissing, "show_refused", True),
    (WriteFailed, "show_cannot_record", True),
)


class SessionAttach:
    """Finding the participant for a page, and following or letting go of their session."""

    def _arrive(self, query: dict[str, str | None], cookie: str = "") -> None:
        """The open link (``?study=...``): the participant its recruiting ID names, created on
        the first arrival (their page's address then becomes their own link)."""
        peer = self.app.gate.peer(self.client.client_id)  # X-Forwarded-For from trusted proxies
        arrival = self.app.open_link.arrive(query, cookie, None if is_loopback(peer) else peer)
        if arrival.record is None:
            self.pages.show_arrival(arrival.kind, arrival.id_param)
            return
        if arrival.kind == "created":
            recruit.remember_arrival(self.client, arrival.cookie)
            recruit.remember_own_link(self.client, arrival.token)
        self._attach("", record=arrival.record)

    def _recruitment(self) -> Any:
        session = self.session
        return (session.protocol if session is not None else self.app.protocol).recruitment

    def _attach(self, token: str, record: Any = None, again: bool = False) -> str | None:
        """Find the participant for ``token`` (or ``record``, from the open link); show them
        where they are. Error text or None. ``again``: a retry after a refused write (its page
        is up, its line was logged)."""
        try:
            if record is not None:
                session = self.app.registry.session_for(record)
            else:
                session = self.app.registry.get(token) if token else None
        except Exception as e:
            if isinstance(e, WriteFailed):
                self._retry = (time.monotonic() + RETRY_ATTACH_S, token, record)
                if again:
                    return None
            for kind, page, logged in NO_SESSION_PAGES:
                if isinstance(e, kind):
                    if logged:
                        log.error("client %s: %s", self.client.client_id, e)
                    getattr(self.pages, page)()
                    return None
            # A folder the session cannot be built from: only this page fails.
            log.exception("client %s: no session could be built", self.client.client_id)
            self.pages.show_unavailable()
            return None
        if session is None:
            # Never the code itself (it may be someone's valid token); counted per address and
            # interval, as a flood of wrong codes would flood the log (gate.note).
            gate, cid = self.app.gate, self.client.client_id
            if not token:
                gate.note("no_code", cid, "no link code")
            elif gate.wrong_code(
                cid, f"link code not recognised ({len(token)} characters)", self._stop_page
            ):
                return "Too many wrong codes. Please open your link again."  # closed
            if self.pages.page != "code":
                self.pages.show_code_entry(token)
            return "This code is not recognised. Please check it and try again."
        self.app.gate.admitted(self.client.client_id)
        self.token = token
        # The session first: once claimed, this page is what app.client_for gives the others
        # (a test saw it claimed with no session yet, under load).
        self.session = session
        self.app.claim(session.participant_id, self)
        self._record("browser_connected", client=self.client.client_id, **self._hello_info)
        self._unsubscribe = session.add_listener(self._listener)
        terrain = session.terrain()
        if terrain is not None:
            self._terrain(terrain)
        self._show(session.view())
        log.info("client %s: participant %s", self.client.client_id, session.participant_id)
        return None

    def submit_code(self, code: str) -> str | None:
        if not code:
            return "Please type the access code from your link."
        known = self.app.store.by_token(code) is not None
        if not known and PID_RE.match(code.upper()):
            self.app.gate.wrong_code(self.client.client_id, "a participant ID typed as the code")
            return (
                f"{code.upper()} is your participant ID (the one you quote), not the access "
                "code. The access code is the long code at the end of your link, after ?p=."
            )
        # The URL learns the code before the next page is drawn, so a reload as soon as that page
        # shows resumes it; an unknown code never reaches the URL.
        if known:
            self.bridge.remember_token(code)
        return self._attach(code)

    def let_go(self, session: Session, follow: bool = False) -> None:
        """The registry released ``session`` (it ended): stop following it, leave the page as it
        is (a reload rebuilds the session from disk). ``follow``: it was stopped by a refused
        write and the disk takes writes again: show the session built again from the log (the
        registry lets it be built once this one is closed), as a reload would."""
        if self.session is session:
            if self._unsubscribe is not None:
                self._unsubscribe()
                self._unsubscribe = None
            self.session = None
            if follow:
                self._phase, self._confirming, self._shown = None, 0, (0, float("inf"))
                self._attach(self.token, record=session.record)
