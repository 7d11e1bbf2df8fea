"""One connected browser of the participant app (``web/app.py``): ``ClientApp``.

It owns that browser's key bridge, scene renderer and pages, and its worker
(``web/connection_worker.py``) that does everything slow or order-sensitive for it: session calls,
GUI rebuilds, scene pushes. Nothing about a participant lives here: the ``Session`` (found through
the ``SessionRegistry`` by the token in the link, ``?p=<token>``) is the authority, so a reloaded
page asks the session's view and resumes wherever the participant was. With the protocol's
``[recruitment]`` table the study's open link (``?study=<name>&PROLIFIC_PID=...``, the hello's URL
parameters) finds or creates the participant instead (``server/open_link.py``; ``web/recruit.py``
has its pages, the platform's codes and the done page's way back); with ``[device]`` the page is
checked before consent (``web/device_check.py``).

Threads, and what each may do:
- viser's event loop runs the key callback (in arrival order): it calls ``Session.set_keys``
  (trivial by contract) and posts anything else to the worker;
- the session's threads call our listener: it stores the latest frame or posts the event and
  returns at once, so a slow browser never slows the game loop;
- viser's thread pool runs button callbacks: they only post to the worker;
- the worker pushes at most one scene update per incoming frame (the game runs at 50 Hz).

What the page reports beyond keys: it confirms each break page on screen ("shown": the session's
pause starts then, and a key counts as a start only if it went down after that report), says
when it is hidden, loses focus or is being unloaded ("page": an episode in play is then aborted,
as it is when the page detaches or another window takes the participant over), and sends its
frame count and hidden time about once a second ("stats"); during play the worker also pings it
twice a second. These go into the session's ``PageQuality`` (per-episode figures in
``episode_end``), and every message keeps the session's ``last_seen``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import viser

from study_server.paths import WEB_ASSETS
from study_server.server.recruitment import STUDY_PARAM
from study_server.server.session import ENDED, Phase, Session
from study_server.server.session.texts import CONNECTION_LOST_TEXT
from study_server.server.survey import SurveyError
from study_server.web import recruit
from study_server.web.connection_worker import ConnectionWorker
from study_server.web.device_check import DeviceCheck
from study_server.web.gate import closed_as
from study_server.web.keys import KeyBridge, KeyMessage
from study_server.web.notice_pages import LONG_CODE_TEXT
from study_server.web.pages import Pages
from study_server.web.scene import SceneRenderer, configure_client, fit_fov
from study_server.web.session_attach import SessionAttach
from study_server.web.viser_internals import live_connection, run_js

if TYPE_CHECKING:
    from study_server.web.app import StudyApp

log = logging.getLogger(__name__)

PING_EVERY_S = 0.5  # round trips measured during play (one RunJavascript each: cheap)
# "page" states that end an episode in play, and the episode_aborted reason each gives
# ("leaving": pagehide, the page is being closed, reloaded or navigated away: it detaches).
ABORTING_STATES = {"hidden": "hidden", "blurred": "blurred", "leaving": "detached"}
PAGE_JS = WEB_ASSETS / "page.js"


class ClientApp(SessionAttach):
    """One connected browser: its key bridge, renderer, pages and worker thread."""

    def __init__(self, app: StudyApp, client: viser.ClientHandle):
        self.app = app
        self.client = client
        self.session: Session | None = None
        self.token = ""
        self.rtt_ms: deque[float] = deque(maxlen=50)
        # (seq, event_ms, client_ms, server_ms) of the last key payloads; the bench reads it.
        self.key_log: deque[tuple[int, float, float, float]] = deque(maxlen=10_000)
        # Started by the first task: a page that never says anything costs no thread.
        self.worker = ConnectionWorker(
            f"web-client-{client.client_id}", f"client {client.client_id}", idle=self._idle
        )
        self._frame: Any = None  # latest undrawn frame (the listener only replaces it)
        self._frame_lock = threading.Lock()
        self._unsubscribe: Callable[[], None] | None = None
        self._phase: str | None = None  # last phase shown; read by the key callback
        self._mask = 0
        self._last_view: Any = None
        self._hello_info: dict[str, Any] = {}
        self.reloaded = False  # this page was loaded by a reload (its hello says so)
        self._confirming = 0  # the break this page was asked to confirm on screen
        self._shown = (0, float("inf"))  # (break id, page ms) the page last reported on screen
        self._held_before_shown = 0  # keys held when it did, and held ever since
        self._hidden = self._blurred = self._leaving = False
        self._next_ping = 0.0
        # (when, token, record): the session could not be opened, the disk refusing its log;
        # tried again then, until it opens (a full disk grown, space freed).
        self._retry: tuple[float, str, Any] | None = None

        configure_client(client)
        chrome = {"title": app.protocol.page_title, "lost": CONNECTION_LOST_TEXT}
        run_js(
            client,
            PAGE_JS.read_text(encoding="utf-8")
            + f"\nwindow.__avePage.configure({json.dumps(chrome)});",
        )
        self.renderer = SceneRenderer(client)
        client.camera.on_update(self._on_camera)
        self.pages = Pages(client, self, self.post)
        self.pages.code_text = lambda page: recruit.code_text(self._recruitment(), page)
        self.pages.return_button = lambda: recruit.return_button(self._recruitment())
        self.pages.show_connecting()
        self.device = DeviceCheck(self)
        self.bridge = KeyBridge(client, self._on_key)
        # Its websocket, read when it goes: the gate may have closed it (``gate.closed_as``).
        self._conn = live_connection(app.server, client.client_id)
        app.gate.on_close(self._conn, lambda why: self.post(lambda: self._gate_closed(why)))

    # ---- called from other threads: trivial ----
    def post(self, fn: Callable[[], None]) -> None:
        self.worker.post(fn)

    def _on_key(self, msg: KeyMessage) -> None:
        """viser's event loop, in arrival order."""
        session = self.session
        if session is not None:
            session.seen()
        if msg.kind == "keys":
            self._log_key(msg)
            rising = msg.mask & ~self._mask
            self._mask = msg.mask
            self._held_before_shown &= msg.mask
            if session is not None:
                session.set_keys(msg.mask, msg.seq, msg.client_ms)
                session.quality.key_message()
                # The instructions say an arrow key starts the next episode, too.
                if rising and self._phase == Phase.BREAK:
                    self._start(session, msg)
        elif msg.kind == "start":
            self._log_key(msg)
            if session is not None and self._phase == Phase.BREAK:
                self._start(session, msg)
        elif msg.kind == "hello":
            self.post(lambda: self._hello(msg))
        elif (
            msg.kind == "pong"
            and self._phase == Phase.DEVICE_CHECK
            and self.bridge.answers(msg.sent_ms)
        ):
            self.device.pong(msg.server_ms - msg.sent_ms)  # in its device_check event
        elif msg.kind == "device" and msg.device is not None:
            self.post(lambda: self.device.report(msg.device))
        elif msg.kind == "pong" and self.bridge.answers(msg.sent_ms):
            rtt = msg.server_ms - msg.sent_ms
            self.rtt_ms.append(rtt)
            if session is not None:
                session.quality.rtt(rtt)
            if self._phase != Phase.PLAYING:  # one per break; during play only the episode's
                self.post(lambda: self._record("browser_rtt", rtt_ms=round(rtt, 3)))
        elif msg.kind == "shown":
            self._shown = (msg.break_id, msg.client_ms)
            self._held_before_shown = self._mask
            if session is not None:
                self.post(lambda: session.break_shown(msg.break_id))
        elif msg.kind == "page":
            self._page_state(session, msg.state)
        elif msg.kind == "stats" and session is not None:
            session.quality.frames(msg.frames, msg.span_ms, msg.hidden_ms, msg.segment)

    def _start(self, session: Session, msg: KeyMessage) -> None:
        """A start key: it counts for the break this page had shown when the key went down
        (none if it went down before), deliberately if no key was held since then."""
        down = msg.event_ms if msg.event_ms is not None else msg.client_ms
        break_id, shown_ms = self._shown
        seen = break_id if down >= shown_ms else -1
        deliberate = self._held_before_shown == 0
        self.post(lambda: session.press_start(seen, deliberate))

    def _page_state(self, session: Session | None, state: str) -> None:
        if state in ("hidden", "visible"):
            self._hidden = state == "hidden"
        elif state in ("blurred", "focused"):
            self._blurred = state == "blurred"
        elif state == "leaving":
            self._leaving = True
        reason = ABORTING_STATES.get(state)
        if reason is not None and session is not None:
            self.post(lambda: session.abort_episode(reason))  # ignored unless playing

    def _log_key(self, msg: KeyMessage) -> None:
        te = msg.event_ms if msg.event_ms is not None else msg.client_ms
        self.key_log.append((msg.seq, te, msg.client_ms, msg.server_ms))

    def _listener(self, kind: str, payload: object) -> None:
        """The session's threads (the game loop for frames): copy and return."""
        if kind == "frame":
            with self._frame_lock:
                self._frame = payload
            self.worker.wake()
            return
        # A frame still undrawn came first: it goes before this event (else the episode's last
        # frame could relight the flames on the break screen).
        frame = self._take_frame()
        if frame is not None:
            self.post(lambda: self._draw(frame))
        if kind == "view":
            self.post(lambda: self._show(payload))
        elif kind == "terrain":
            self.post(lambda: self._terrain(payload))

    def _take_frame(self) -> Any:
        with self._frame_lock:
            frame, self._frame = self._frame, None
        return frame

    def _on_camera(self, camera: viser.CameraHandle) -> None:
        # The window was resized: keep the whole world in view.
        self.renderer.set_aspect(camera.aspect)
        fov = fit_fov(camera.aspect)
        if abs(fov - camera.fov) > 1e-3:
            camera.fov = fov

    # ---- the worker ----
    def _idle(self) -> None:
        """Between tasks: the latest frame, and a ping now and then in play."""
        frame = self._take_frame()
        if frame is not None:
            self._draw(frame)
        if self._phase == Phase.PLAYING and time.monotonic() >= self._next_ping:
            self._next_ping = time.monotonic() + PING_EVERY_S
            self.bridge.ping()
        retry = self._retry
        if retry is not None and self.session is None and time.monotonic() >= retry[0]:
            self._retry = None
            self._attach(retry[1], record=retry[2], again=True)

    def _hello(self, msg: KeyMessage) -> None:
        if self.session is not None:
            return  # a repeated hello (e.g. the page re-ran keys.js): already attached
        self._hello_info = dict(msg.extra)
        if "nav" in self._hello_info:  # how the page was loaded: "navigate", "reload", ...
            self._hello_info["navigation"] = self._hello_info.pop("nav")
        self.reloaded = self._hello_info.get("navigation") == "reload"
        if msg.stopped:  # this page reached the wrong-code limit before its reconnect
            self.pages.show_too_many_codes()
            return
        if msg.long_token:  # no access code is this long: the link was damaged (issue 27)
            cid = self.client.client_id
            if not self.app.gate.wrong_code(cid, "link code too long", self._stop_page):
                self.pages.show_code_entry("(cut)", LONG_CODE_TEXT)
            return
        if not msg.token and STUDY_PARAM in msg.query:
            self._arrive(msg.query, msg.cookie)
        else:
            self._attach(msg.token)

    def _gate_closed(self, why: str) -> None:
        """The gate is closing this page's connection (``why``: ``gate.closed_as``'s words):
        the episode in play stops now, under that reason."""
        if self.session is not None and not self.app.stopping:
            self.session.abort_episode(why)

    def _stop_page(self) -> None:
        """The wrong-code limit: the page says why before the gate closes its connection, and
        its reconnects say it again (``KeyBridge.stop``) instead of asking for a code."""
        self.pages.show_too_many_codes()
        self.bridge.stop()
        self.client.flush()

    def _show(self, view: Any) -> None:
        if self.session is None:
            return
        self._last_view = view
        entering = view.phase != self._phase
        self._phase = view.phase
        # The lander shows only around episodes (the next frame shows it again); the terrain
        # stays as a backdrop.
        if view.phase not in (Phase.BREAK, Phase.PLAYING):
            self.renderer.set_bodies_visible(False)
        if view.phase == Phase.BREAK:
            self.renderer.flames_off()
            if entering:
                self.bridge.ping()  # one round trip per break: cheap, and the page is idle
        self.pages.show(view)
        if view.phase == Phase.BREAK and view.break_id != self._confirming:
            # After the page's GUI messages: the page answers once it has drawn them.
            self._confirming = view.break_id
            progress = f"episode {view.episode} of {view.episodes_in_block}"
            self.bridge.confirm_shown(view.break_id, [view.block_title or "", progress])
        if entering and view.phase in (Phase.PLAYING, Phase.BREAK):
            # The page measures each episode on its own (frames, hidden time): see segment.
            terrain = self.session.terrain() if view.phase == Phase.PLAYING else None
            self.bridge.segment(terrain.episode_key if terrain is not None else "")
        if view.phase == Phase.PLAYING and (self._hidden or self._blurred):
            # The episode started as the page went away (the report crossed the start).
            self.session.abort_episode("hidden" if self._hidden else "blurred")

    def _terrain(self, terrain: Any) -> None:
        self.renderer.set_terrain(
            terrain.polyline, terrain.flag_x, terrain.pad_y, key=terrain.episode_key
        )

    def _draw(self, frame: Any) -> None:
        if self._phase not in (Phase.BREAK, Phase.PLAYING):
            return  # a late frame of the last episode: the survey shows no lander
        if frame.episode_key != self.renderer.terrain_key and self.session is not None:
            terrain = self.session.terrain()  # joined mid-episode, or a terrain event pending
            if terrain is not None and terrain.episode_key == frame.episode_key:
                self._terrain(terrain)
        self.renderer.draw(frame.lander, frame.legs, frame.main_on, frame.side)

    def _record(self, type: str, **fields: Any) -> None:
        """An event in the participant's log: which browser, how far away (design: screen and
        record the connection). Never fatal: the session may be closing."""
        session = self.session
        if session is None or session.view().phase in ENDED:  # it records nothing more
            return
        try:
            session.recorder.event(type, **fields)
        except Exception:
            log.warning("client %s: could not record %s", self.client.client_id, type)

    def detach(self, show_elsewhere: bool, abort: str | None = None) -> None:
        """Stop following the session (another window took it over, or we disconnected); an
        episode in play is aborted with ``abort`` (default: "taken_over" / "detached")."""
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        if self.session is not None:
            reason = "other_window" if show_elsewhere else "disconnected"
            # left: the page said it was being unloaded (closed, reloaded, navigated away)
            # before its connection closed; else the connection was lost.
            self._record(
                "browser_detached", client=self.client.client_id, reason=reason, left=self._leaving
            )
            self.session.quality.disconnect()
            if not self.app.stopping:  # a server stop is the session's own "closed"
                abort = abort or closed_as(self._conn)  # the gate's limits, named
                abort = abort or ("taken_over" if show_elsewhere else "detached")
                self.session.abort_episode(abort)
            log.info(
                "client %s: %s %s", self.client.client_id,
                "gave up to another window:" if show_elsewhere else "disconnected from",
                self.session.participant_id,
            )  # fmt: skip
        session, self.session = self.session, None
        if session is not None and self._mask:
            # Never leave an engine burning for a browser that is gone.
            session.set_keys(0, 2**31 - 1, time.time() * 1e3)
            self._mask = 0
        if show_elsewhere:
            self.pages.show_elsewhere()

    # ---- Controller, for the pages (worker thread) ----
    def accept_consent(self) -> None:
        if self.session is not None:
            self.session.accept_consent()

    def finish_instructions(self) -> None:
        if self.session is not None:
            self.session.finish_instructions()

    def answer_survey(self, item_id: str, value: int) -> str | None:
        if self.session is None:
            return "The session is not connected; please reload the page."
        try:
            self.session.answer_survey(item_id, value)
        except SurveyError as e:
            log.warning("client %s: survey answer refused: %s", self.client.client_id, e)
            return "That answer could not be saved; please choose it again."
        return None

    def submit_survey(self, answers: dict[str, int]) -> str | None:
        if self.session is None:
            return "The session is not connected; please reload the page."
        try:
            self.session.submit_survey(answers)
        except SurveyError as e:
            items = [it.id for it in self._last_view.survey] if self._last_view else []
            nums = [str(items.index(i) + 1) if i in items else i for i in e.missing]
            if not nums:
                return str(e)
            return "Please answer every question. Still unanswered: " + ", ".join(nums) + "."
        return None

    def return_to_platform(self) -> None:
        # Nothing to record: the session was done (and said so) as the survey was submitted;
        # the button may come long after the session was let go from memory.
        back = recruit.return_button(self._recruitment())
        if back is not None:
            recruit.redirect(self.client, back[1])

    def start_device_check(self) -> None:
        self.device.start()

    def no_keyboard(self) -> None:
        self.device.no_keyboard()

    @property
    def closed(self) -> bool:
        return self.worker.closed

    def close(self) -> None:
        if self.bridge.dropped:
            log.warning("client %s: %d page messages dropped", self.client.client_id,
                        self.bridge.dropped)  # fmt: skip
        self.worker.close(last=lambda: self.detach(show_elsewhere=False))
