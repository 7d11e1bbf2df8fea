"""`study-server serve`: the participant-facing web app (a viser server).

One ``ClientApp`` per browser connection, created on connect and dropped on disconnect. It owns
that browser's key bridge, scene renderer and pages, and one worker thread that does everything
slow or order-sensitive for it: session calls, GUI rebuilds, scene pushes. Nothing about a
participant lives here: the ``Session`` (found through the ``SessionRegistry`` by the token in
the link, ``?p=<token>``) is the authority, so a reloaded page asks the session's view and
resumes wherever the participant was. With the protocol's ``[recruitment]`` table the study's
open link (``?study=<name>&PROLIFIC_PID=...``, the hello's URL parameters) finds or creates the
participant instead (``server/open_link.py``; ``web/recruit.py`` has its pages, the platform's
codes and the completion redirect); with ``[device]`` the page is checked before consent
(``web/device_check.py``).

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
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro
import viser

from study_server.paths import DATA, STUDY_PROTOCOL, WEB_ASSETS
from study_server.server.bonus_pool import BonusPool
from study_server.server.lock import check_lock
from study_server.server.open_link import OpenLink
from study_server.server.protocol import Protocol, ProtocolError, checks_help, load_protocol
from study_server.server.recruitment import STUDY_PARAM
from study_server.server.registry import RELEASE_AFTER_S, SessionRegistry
from study_server.server.serve_address import record as record_serve_address
from study_server.server.session import ENDED, Phase, Session
from study_server.server.storage import (
    PID_RE,
    EventLogMissing,
    ParticipantAbandoned,
    ParticipantBusy,
    ParticipantScreenedOut,
    ParticipantStore,
    ParticipantWithdrawn,
)
from study_server.server.survey import SurveyError
from study_server.web import recruit
from study_server.web.device_check import DeviceCheck
from study_server.web.gate import Gate, GateLimits, OriginPolicy, check_serve_address, exposure
from study_server.web.keys import KeyBridge, KeyMessage, run_js
from study_server.web.pages import Pages
from study_server.web.scene import SceneRenderer, configure_client, configure_server, fit_fov
from study_server.web.stop_signal import StopSignal
from study_server.writes import WriteFailed, free_space_problem

log = logging.getLogger(__name__)

DEFAULT_PROTOCOL = STUDY_PROTOCOL
PING_EVERY_S = 0.5  # round trips measured during play (one RunJavascript each: cheap)
# "page" states that end an episode in play, and the episode_aborted reason each gives
# ("leaving": pagehide, the page is being closed, reloaded or navigated away: it detaches).
ABORTING_STATES = {"hidden": "hidden", "blurred": "blurred", "leaving": "detached"}
PAGE_JS = WEB_ASSETS / "page.js"
# The control panel (the HUD) is docked beside the play area, never over it: the canvas is the
# rest of the window and the camera fits the world into it (scene.fit_fov).
HUD_WIDTH_PX = 220


class ClientApp:
    """One connected browser: its key bridge, renderer, pages and worker thread."""

    def __init__(self, app: StudyApp, client: viser.ClientHandle):
        self.app = app
        self.client = client
        self.session: Session | None = None
        self.token = ""
        self.rtt_ms: deque[float] = deque(maxlen=50)
        # (seq, event_ms, client_ms, server_ms) of the last key payloads; the bench reads it.
        self.key_log: deque[tuple[int, float, float, float]] = deque(maxlen=10_000)
        self._tasks: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._wake = threading.Event()
        self._closed = threading.Event()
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

        configure_client(client)
        run_js(
            client,
            PAGE_JS.read_text(encoding="utf-8")
            + f"\nwindow.__avePage.configure({json.dumps({'title': app.protocol.page_title})});",
        )
        self.renderer = SceneRenderer(client)
        client.camera.on_update(self._on_camera)
        self.pages = Pages(client, self, self.post)
        self.pages.code_text = lambda page: recruit.code_text(self._recruitment(), page)
        self.pages.show_connecting()
        self.device = DeviceCheck(self)
        self._completed = False  # the completion redirect was sent
        self.bridge = KeyBridge(client, self._on_key)
        # Started by the first task: a page that never says anything costs no thread.
        self._thread = threading.Thread(
            target=self._run, name=f"web-client-{client.client_id}", daemon=True
        )
        self._start_lock = threading.Lock()

    # ---- called from other threads: trivial ----
    def post(self, fn: Callable[[], None]) -> None:
        self._tasks.put(fn)
        if self._thread.ident is None:
            with self._start_lock:
                if self._thread.ident is None:
                    self._thread.start()
        self._wake.set()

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
            self._wake.set()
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
    def _run(self) -> None:
        while not self._closed.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            try:
                while True:
                    try:
                        task = self._tasks.get_nowait()
                    except queue.Empty:
                        break
                    task()
                    if self._closed.is_set():
                        return
                frame = self._take_frame()
                if frame is not None:
                    self._draw(frame)
                if self._phase == Phase.PLAYING and time.monotonic() >= self._next_ping:
                    self._next_ping = time.monotonic() + PING_EVERY_S
                    self.bridge.ping()
            except Exception:  # one bad update must not kill this browser's page
                log.exception("client %s: worker task failed", self.client.client_id)

    def _hello(self, msg: KeyMessage) -> None:
        if self.session is not None:
            return  # a repeated hello (e.g. the page re-ran keys.js): already attached
        self._hello_info = dict(msg.extra)
        if "nav" in self._hello_info:  # how the page was loaded: "navigate", "reload", ...
            self._hello_info["navigation"] = self._hello_info.pop("nav")
        self.reloaded = self._hello_info.get("navigation") == "reload"
        if not msg.token and STUDY_PARAM in msg.query:
            self._arrive(msg.query, msg.cookie)
        else:
            self._attach(msg.token)

    def _arrive(self, query: dict[str, str | None], cookie: str = "") -> None:
        """The open link (``?study=...``): the participant its recruiting ID names, created on
        the first arrival (their page's address then becomes their own link)."""
        arrival = self.app.open_link.arrive(query, cookie)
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

    def _attach(self, token: str, record: Any = None) -> str | None:
        """Find the participant for ``token`` (or ``record``, from the open link); show them
        where they are. Error text or None."""
        try:
            if record is not None:
                session = self.app.registry.session_for(record)
            else:
                session = self.app.registry.get(token) if token else None
        except ParticipantScreenedOut:
            self.pages.show_screened_out()
            return None
        except ParticipantWithdrawn:
            self.pages.show_withdrawn()
            return None  # the page says why; nothing is recorded for a withdrawn participant
        except ParticipantAbandoned:
            self.pages.show_abandoned()
            return None  # the same for a participant whose session was abandoned
        except ParticipantBusy as e:  # another server process records this participant
            log.error("client %s: %s", self.client.client_id, e)
            self.pages.show_unavailable()
            return None
        except EventLogMissing as e:  # their recordings would be overwritten: the experimenter
            log.error("client %s: %s", self.client.client_id, e)
            self.pages.show_refused()
            return None
        except WriteFailed as e:  # the disk refuses their log (full?): nothing can be recorded
            log.error("client %s: %s", self.client.client_id, e)
            self.pages.show_cannot_record()
            return None
        except Exception:  # a folder the session cannot be built from: only this page fails
            log.exception("client %s: no session could be built", self.client.client_id)
            self.pages.show_unavailable()
            return None
        if session is None:
            # One line per refusal, never the code itself (it may be someone's valid token).
            log.warning(
                "client %s: %s", self.client.client_id,
                f"link code not recognised ({len(token)} characters)" if token else "no link code",
            )  # fmt: skip
            if token and self.app.gate.wrong_code(self.client.client_id):
                return "Too many wrong codes. Please open your link again."  # closed
            if self.pages.page != "code":
                self.pages.show_code_entry(token)
            return "This code is not recognised. Please check it and try again."
        self.app.gate.admitted(self.client.client_id)
        self.token = token
        self.app.claim(session.participant_id, self)
        self.session = session
        self._record("browser_connected", client=self.client.client_id, **self._hello_info)
        self._unsubscribe = session.add_listener(self._listener)
        terrain = session.terrain()
        if terrain is not None:
            self._terrain(terrain)
        self._show(session.view())
        log.info("client %s: participant %s", self.client.client_id, session.participant_id)
        return None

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
        if view.phase == Phase.DONE and not self._completed:
            self._completed = True
            self.post(self._complete)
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

    def finish_debrief(self) -> None:
        if self.session is not None:
            self.session.finish_debrief()

    def submit_code(self, code: str) -> str | None:
        if not code:
            return "Please type the access code from your link."
        known = self.app.store.by_token(code) is not None
        if not known and PID_RE.match(code.upper()):
            self.app.gate.wrong_code(self.client.client_id)
            return (
                f"{code.upper()} is your participant ID (the one you quote), not the access "
                "code. The access code is the long code at the end of your link, after ?p=."
            )
        # The URL learns the code before the next page is drawn, so a reload as soon as that page
        # shows resumes it; an unknown code never reaches the URL.
        if known:
            self.bridge.remember_token(code)
        return self._attach(code)

    def let_go(self, session: Session) -> None:
        """The registry released ``session`` (it ended): stop following it, leave the page as it
        is (a reload rebuilds the session from disk)."""
        if self.session is session:
            if self._unsubscribe is not None:
                self._unsubscribe()
                self._unsubscribe = None
            self.session = None

    def start_device_check(self) -> None:
        self.device.start()

    def no_keyboard(self) -> None:
        self.device.no_keyboard()

    def _complete(self) -> None:
        """The session is done: once its worker has written its last record (a fine-tune may
        still be running), send the page to the platform's completion address."""
        session, spec = self.session, self._recruitment()
        url = spec.url("completion") if spec is not None else None
        if session is None or url is None:
            return
        if not session.wait_idle(timeout=60.0):
            log.warning("client %s: %s still busy: no redirect (the page shows the code)",
                        self.client.client_id, session.participant_id)  # fmt: skip
            return
        self._record("completion_redirect")  # fsynced before the page leaves
        recruit.redirect(self.client, url)

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def close(self) -> None:
        if self.bridge.dropped:
            log.warning("client %s: %d page messages dropped", self.client.client_id,
                        self.bridge.dropped)  # fmt: skip
        self.post(lambda: self.detach(show_elsewhere=False))
        self.post(self._closed.set)


class StudyApp:
    """The viser server with one ClientApp per connected browser."""

    def __init__(
        self,
        protocol: Protocol,
        store: ParticipantStore,
        host: str = "127.0.0.1",
        port: int = 8080,
        verbose: bool = False,
        lock_sha256: str | None = None,
        limits: GateLimits | None = None,
        base_url: str | None = None,
        release_after_s: float | None = RELEASE_AFTER_S,
        open_link_per_minute: int = 20,
        open_link_max: int = 1000,
    ):
        self.protocol = protocol
        self.store = store
        self.base_url = base_url
        # The sessions' deferred bonuses are settled in one child process, off this process's
        # GIL (server/bonus_pool.py); it starts with the first settle, or ``start_children``.
        self.bonus_pool = BonusPool()
        self.registry = SessionRegistry(
            store, protocol, lock_sha256=lock_sha256, release_after_s=release_after_s,
            on_release=self._released, bonus_pool=self.bonus_pool,
        )  # fmt: skip
        self.open_link = OpenLink(
            store, protocol, per_minute=open_link_per_minute, max_participants=open_link_max
        )
        # Who may connect and how much they may send: web/gate.py.
        self.gate = Gate(limits or GateLimits(), OriginPolicy(host, base_url))
        with self.gate.installed():
            self.server = viser.ViserServer(
                host=host, port=port, label="Lunar Lander", verbose=verbose
            )
        self.gate.bind(self.server)
        configure_server(self.server, HUD_WIDTH_PX, "medium")
        self.clients: dict[int, ClientApp] = {}
        self._owner: dict[str, ClientApp] = {}  # participant id -> the browser showing it
        self.stopping = False
        self._lock = threading.Lock()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def port(self) -> int:
        return self.server.get_port()

    def url(self, token: str | None = None) -> str:
        base = f"http://{self.server.get_host()}:{self.port}/"
        if self.base_url:
            base = self.base_url.rstrip("/") + "/"
        return base + (f"?p={token}" if token else "")

    # async: viser awaits these in order on its event loop, so a quick reconnect can never see
    # its disconnect handled before its connect.
    async def _connect(self, client: viser.ClientHandle) -> None:
        c = ClientApp(self, client)
        with self._lock:
            self.clients[client.client_id] = c

    async def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            c = self.clients.pop(client.client_id, None)
            if c is not None:
                for pid, owner in list(self._owner.items()):
                    if owner is c:
                        del self._owner[pid]
        if c is not None:
            c.close()

    def claim(self, participant_id: str, client: ClientApp) -> None:
        """``client`` now shows this participant; a window that showed them before lets go."""
        with self._lock:
            old = self._owner.get(participant_id)
            self._owner[participant_id] = client
        if old is not None and old is not client:
            why = "reloaded" if client.reloaded else "taken_over"
            old.post(lambda: old.detach(show_elsewhere=True, abort=why))

    def _released(self, participant_id: str, session: Session) -> None:
        with self._lock:
            owner = self._owner.pop(participant_id, None)
        if owner is not None:
            owner.post(lambda: owner.let_go(session))

    def client_for(self, participant_id: str) -> ClientApp | None:
        with self._lock:
            return self._owner.get(participant_id)

    def stop(self) -> None:
        self.stopping = True
        with self._lock:
            clients = list(self.clients.values())
        for c in clients:
            c.close()
        for c in clients:  # their last events (browser_detached) go in before the logs close
            c._thread.join(timeout=5.0)
        self.server.stop()
        self.registry.close_all()
        self.bonus_pool.close()


def open_link_url(base: str, study: str, spec: Any) -> str:
    """The study's open link as the platform should send people to it (its placeholders)."""
    fill = "{{{{%{}%}}}}" if spec.platform == "prolific" else "<{}>"
    params = "".join(f"&{p}={fill.format(p)}" for p in (spec.id_param, *spec.params))
    return f"{base}?{STUDY_PARAM}={study}{params}"


@dataclass
class ServeConfig:
    """Serve the study to participants' browsers (open the link `participant new` printed)."""

    protocol: Annotated[
        Path,
        tyro.conf.arg(help="Protocol file (blocks, copilots, survey, texts). " + checks_help()),
    ] = DEFAULT_PROTOCOL
    data: Path = DATA
    """Participant data folder (one sub-folder per participant). Refused with less free space
    than the protocol's min_free_mb (about one whole session's recordings); a
    session whose writes the disk refuses stops with a recording_failed event."""
    host: str = "127.0.0.1"
    """Address to listen on; 0.0.0.0 to accept other machines on the lab network (then give
    --base-url). Beyond loopback without https in front, serve warns at start."""
    port: int = 8080
    """Port to listen on (the next free one is taken if it is busy)."""
    allow_outside_paths: bool = False
    """Let the protocol's texts and checkpoints lie anywhere (default: in its project or folder)."""
    base_url: str | None = None
    """The address participants open, as `participant new --base-url` writes it in their links
    (https://... when TLS is in front); a page from any other origin is refused. Without it only
    this machine's own pages (localhost, 127.0.0.1) and the --host address are accepted."""
    limits: Annotated[GateLimits, tyro.conf.OmitArgPrefixes] = GateLimits()
    lock: Path | None = None
    """A pre-registration lock (`study-server lock`): refuse to start, one line per difference,
    unless the protocol, its texts and copilots and the code are as locked; every session then
    records the lock's sha256."""
    monitor_port: int | None = None
    """Also serve the experimenter's live monitor on this port (README, "Watching a study"): every
    participant's phase, connection and errors, and their game live. Its link, with a secret
    drawn at each start (?k=...), is printed."""
    monitor_host: str = "127.0.0.1"
    """Address of the monitor; any other than loopback lets other machines in (they still need
    the link's secret)."""
    release_after_s: float = RELEASE_AFTER_S
    """Let a participant's session go from memory once no page has shown it for this long (it is
    rebuilt from disk, where it was, when their link is opened again); ended ones go after 5 s."""
    workers: int = 1
    """Serve from this many processes sharing the data folder (web/workers.py): this port then
    only sends each participant on to the worker that serves them (the next free ports). One per
    participant expected at once (about 550 MB each) held 8 at 50 Hz on 2 cores (README)."""
    open_link_per_minute: int = 20
    """The open link (the protocol's [recruitment] table) creates at most this many new
    participants in any minute; more are asked to try again (one log line each)."""
    open_link_max: int = 1000
    """... and at most this many in all for the study (then it says the study is full)."""

    def run(self) -> None:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
        if not self.release_after_s > 0:  # also refuses NaN
            raise SystemExit(f"error: --release-after-s must be > 0, got {self.release_after_s}")
        try:
            check_serve_address(self.host, self.base_url)
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
        try:
            protocol = load_protocol(self.protocol, allow_outside=self.allow_outside_paths)
        except ProtocolError as e:  # the same one line as `participant new`
            raise SystemExit(f"error: {e}") from None
        lock = check_lock(self.lock, protocol) if self.lock is not None else None
        low = free_space_problem(self.data, protocol.min_free_mb)
        if low is not None:  # every session would stop mid-way with recording_failed
            raise SystemExit(f"error: {low}")
        if self.workers != 1:
            from study_server.web.workers import serve_workers

            if self.workers < 1:
                raise SystemExit(f"error: --workers must be >= 1, got {self.workers}")
            if self.monitor_port is not None:  # it shows one process's sessions
                raise SystemExit("error: --monitor-port does not work with --workers yet")
            serve_workers(self)
            return
        store = ParticipantStore(self.data)
        for problem in store.problems():  # they are left out; everyone else is served
            print(f"warning: {problem}", flush=True)
        app = StudyApp(
            protocol, store, self.host, self.port, lock_sha256=lock.sha256 if lock else None,
            limits=self.limits, base_url=self.base_url, release_after_s=self.release_after_s,
            open_link_per_minute=self.open_link_per_minute, open_link_max=self.open_link_max,
        )  # fmt: skip
        # First thing once the app exists: a stop that comes during the rest of the start (a
        # service manager's, right after it) closes the sessions too.
        stop = StopSignal()
        # Its imports take a second or two: not at the first participant's first episode end.
        threading.Thread(target=app.bonus_pool.start, name="bonus-child", daemon=True).start()
        app.registry.freeze_gc_when_warm()
        # Participants an earlier run left unfinished: ended as abandoned once past the limits.
        threading.Thread(
            target=app.registry.watch_unfinished, name="watch-unfinished", daemon=True
        ).start()
        record_serve_address(self.data, app.url())  # participant new's links use it
        warning = exposure(self.host, self.base_url)
        if warning is not None:
            print(warning, flush=True)
        print(
            f"study-server: protocol {protocol.name} ({protocol.path}), data in {self.data}\n"
            + (f"Under the lock {lock.path} (sha256 {lock.sha256}).\n" if lock else "")
            + f"Open {app.url()}?p=<token> (the link `study-server participant new` prints).\n"
            + (
                f"Open link for {rec.platform}: {open_link_url(app.url(), protocol.name, rec)}\n"
                if (rec := protocol.recruitment) is not None
                else ""
            )
            + "Ctrl-C stops.",
            flush=True,
        )
        monitor = None
        try:
            if self.monitor_port is not None:
                from study_server.web.monitor import MonitorApp

                monitor = MonitorApp(app.registry, self.monitor_host, self.monitor_port)
                print(f"Monitor, for the experimenter only: {monitor.url()}", flush=True)
            stop.wait()
        finally:
            try:
                app.stop()
            finally:
                if monitor is not None:
                    monitor.stop()
