"""`serve --monitor-port PORT`: the experimenter's live monitor, a second viser server in the
process that serves the study.

Why inside `serve` rather than a `study-server monitor` process of its own: the sessions are live
objects of the serving process (``SessionRegistry``), and most of what the experimenter needs to
see lives only there: the frames of a game in play, when the page last spoke (``last_seen`` is
logged at most once a minute), its latest round trip and frame rate, whether a fine-tune is
running. Another process would see only the disk, could not watch a game, and could not tell a
session in play from one whose server died. So the monitor reads the registry it is given, and
the participants' event logs for the counts (``server/live_status.py``), and writes nothing.

Access: the monitor listens on loopback unless told otherwise (``--monitor-host``), and each start
draws a random secret that its printed link carries (``?k=...``). viser serves its static page to
anyone who asks (it holds no data); the study's data goes only to a connection whose page sent the
link's key (``web_assets/monitor.js``), compared in constant time (``hmac.compare_digest``), one
attempt per connection. Nothing is broadcast: every element is client-scoped and made only after
the key matched; a connection without it sees a refusal and nothing else.

Refresh: one ticker thread rebuilds the board about once a second (``StatusBoard.refresh``) and
posts the table to each page's worker.

Watching: the page picks a participant (or opens the link with ``&w=<id>``); its worker subscribes
a listener to that session that only stores the latest frame, terrain or phase (one attribute
store: no lock, and not even a wake-up, which would hand the worker the GIL on the game loop's
time), so the game loop never waits for the monitor. The worker looks every ``DRAW_EVERY_S`` and
draws the latest frame, if new, with the participant page's ``SceneRenderer``: a slow monitor
drops frames, it never queues them. The bench section ``monitor`` measures the loop's step
interval with and without a watcher, and the listener's time per frame.

Several processes: with ``serve --workers N`` the sessions live in the workers, so the monitor
runs in the entry on a ``RemoteBoard`` (``web/monitor_remote.py``) that reads each worker's feed
(``web/monitor_feed.py``); ``study-server monitor`` does the same with each host's entry. The page
is the same, with the process column filled and a row for each process it cannot read.
"""

from __future__ import annotations

import hmac
import html
import json
import logging
import secrets
import threading
from collections.abc import Callable, Sequence
from typing import Any

import viser

from study_server.paths import WEB_ASSETS
from study_server.server.live_status import ParticipantStatus, StatusBoard
from study_server.server.registry import SessionRegistry
from study_server.server.session import Phase
from study_server.web.client import PAGE_JS
from study_server.web.connection_worker import IDLE_WAIT_S, ConnectionWorker
from study_server.web.gate import Gate, GateLimits, OriginPolicy
from study_server.web.monitor_feed import SEND_EVERY_S
from study_server.web.scene import SceneRenderer, configure_client, configure_server, fit_fov
from study_server.web.viser_internals import gui_uuid, run_js

log = logging.getLogger(__name__)

MONITOR_JS = WEB_ASSETS / "monitor.js"
TITLE = "Study monitor"
REFRESH_S = 1.0
DRAW_EVERY_S = SEND_EVERY_S  # while watching, the worker draws the latest frame this often
NOBODY = "nobody"
PANEL_WIDTH_PX = 820  # the table beside the watched game
CHECKING_TEXT = "Checking this link's key..."
REFUSED_TEXT = (
    "**Refused.** This monitor needs the link `serve` printed at start, with its key (`?k=...`)."
)
# Columns of both tables: (heading, the cell of a row).
COLUMNS: tuple[tuple[str, Callable[[ParticipantStatus], str]], ...] = (
    ("participant", lambda s: s.participant_id),
    ("process", lambda s: s.process),  # the monitor of several (web/monitor_remote.py)
    (
        "phase",
        lambda s: (
            (f"{s.process}: {s.problem}" if s.problem else s.phase)
            + (" (failed)" if s.failed else "")
            + (" (released from memory until their page returns)" if s.released else "")
        ),
    ),
    ("block", lambda s: s.block),
    ("episode", lambda s: s.episode + (f" [{s.progress}]" if s.progress else "")),
    ("last seen", lambda s: "" if s.last_seen_s is None else f"{s.last_seen_s:.0f} s ago"),
    ("page", lambda s: "open" if s.page else "-"),
    ("round trip", lambda s: "" if s.rtt_ms is None else f"{s.rtt_ms:.0f} ms"),
    ("fps", lambda s: "" if s.fps is None else f"{s.fps:.0f}"),
    ("disconnects", lambda s: str(s.disconnects)),
    ("aborted", lambda s: str(s.aborted)),
    ("fine-tune", lambda s: s.finetune),
    ("start", lambda s: s.start),  # in a break: "ready", or what the next start waits for
    ("errors", lambda s: str(s.errors) + (f": {s.last_error}" if s.last_error else "")),
)


def table_html(rows: Sequence[ParticipantStatus], title: str, name: str) -> str:
    """One table (``name``: its id, "active" or "today"); every cell escaped."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h, _ in COLUMNS)
    body = []
    for s in rows:
        cells = "".join(f"<td>{html.escape(cell(s))}</td>" for _, cell in COLUMNS)
        pid, phase = html.escape(s.participant_id), html.escape(s.phase)
        body.append(f'<tr data-pid="{pid}" data-phase="{phase}">{cells}</tr>')
    empty = f'<tr><td colspan="{len(COLUMNS)}">none</td></tr>'
    return (
        f'<h4 style="margin:0.6em 0 0.2em">{html.escape(title)} ({len(rows)})</h4>'
        f'<table id="{name}" style="border-collapse:collapse;font-size:12px;width:100%">'
        f"<thead><tr>{head}</tr></thead><tbody>{''.join(body) or empty}</tbody></table>"
    )


def board_html(active: Sequence[ParticipantStatus], today: Sequence[ParticipantStatus]) -> str:
    style = "<style>#active td,#today td,#active th,#today th{border:1px solid #8884;padding:2px 4px;text-align:left}</style>"  # noqa: E501
    return (
        style
        + table_html(active, "In session", "active")
        + table_html(today, "Today: finished, abandoned or gone", "today")
    )


def new_secret() -> str:
    return secrets.token_urlsafe(24)


class MonitorClient:
    """One connected monitor page: its key check, table, watch choice and worker thread."""

    def __init__(self, app: MonitorApp, client: viser.ClientHandle):
        self.app = app
        self.client = client
        self.authorized = False
        self.refused = False
        self._answered = False
        # The participant app's worker (web/connection_worker.py): started by the first task (the
        # key's check), so a page that never sends its key costs no thread.
        self.worker = ConnectionWorker(
            f"monitor-client-{client.client_id}",
            f"monitor: connection {client.client_id}",
            idle=self._draw_latest,
            wait_s=lambda: DRAW_EVERY_S if self.watched is not None else IDLE_WAIT_S,
        )
        # The watched session's latest frame and terrain, only ever replaced by the listener
        # (one attribute store each: no lock on the game loop's side); the worker draws one when
        # it is not the one it drew last.
        self._frame: Any = None
        self._terrain: Any = None
        self._drawn: tuple[Any, Any] = (None, None)
        self._phase: Phase | None = None  # the watched session's phase
        self.watched: str | None = None
        self.waiting_for: str | None = None  # asked for (``&w=`` or the list), not in session yet
        self._unsubscribe: Callable[[], None] | None = None
        self.renderer: SceneRenderer | None = None
        self._table: Any = None
        self._dropdown: Any = None
        self._watching: Any = None
        self._shown = ("", ())
        self._gate = client.gui.add_text("key", "", visible=False)
        self._gate.on_update(self._on_gate)
        self._notice = client.gui.add_markdown(CHECKING_TEXT)
        uuid = gui_uuid(self._gate)
        # The participant page's chrome too: the tab's title, viser's software-WebGL notice closed.
        chrome = f"\nwindow.__avePage.configure({json.dumps({'title': TITLE})});"
        run_js(client, PAGE_JS.read_text(encoding="utf-8") + chrome)
        run_js(client, MONITOR_JS.read_text(encoding="utf-8") + f"({json.dumps(uuid)});")

    def post(self, fn: Callable[[], None]) -> None:
        self.worker.post(fn)

    async def _on_gate(self, event: viser.GuiEvent) -> None:
        """viser's event loop: the page's one message; checked on the worker."""
        if self._answered:
            return  # one attempt per connection
        self._answered = True
        value = self._gate.value
        self.post(lambda: self._check(value))

    def _check(self, value: str) -> None:
        try:
            data = json.loads(value)
        except ValueError:
            data = {}
        key = data.get("k") if isinstance(data, dict) else None
        ok = isinstance(key, str) and hmac.compare_digest(
            key.encode("utf-8"), self.app.secret.encode("utf-8")
        )
        if not ok:
            self.refused = True
            with self.app._lock:
                self.app.refusals += 1
            self._notice.content = REFUSED_TEXT
            self.app.gate.note("wrong_key", self.client.client_id, "refused: no or a wrong key")
            return
        self.authorized = True
        self.app.gate.admitted(self.client.client_id)
        self._notice.remove()
        gui = self.client.gui
        self._dropdown = gui.add_dropdown("Watch", options=(NOBODY,), initial_value=NOBODY)
        self._dropdown.on_update(lambda _: self.post(lambda: self.watch(self._dropdown.value)))
        self._watching = gui.add_markdown("Watching nobody.")
        self._table = gui.add_html("")
        configure_client(self.client)
        self.renderer = SceneRenderer(self.client)
        self.client.camera.on_update(self._on_camera)
        log.info("monitor: connection %s opened", self.client.client_id)
        self.show_board()
        first = data.get("w")
        if isinstance(first, str) and first:
            self.watch(first)

    def _on_camera(self, camera: viser.CameraHandle) -> None:
        if self.renderer is not None:
            self.renderer.set_aspect(camera.aspect)
        fov = fit_fov(camera.aspect)
        if abs(fov - camera.fov) > 1e-3:
            camera.fov = fov

    # ---- the worker ----
    def show_board(self) -> None:
        """The latest board: tables, the watch choices and the watched participant's line."""
        if not self.authorized:
            return
        board = self.app.board
        active, today = board.active(), board.today()
        text = board_html(active, today)
        pids = tuple(s.participant_id for s in active if s.participant_id)
        if self.watched is not None and self.watched not in pids:
            self.watch(NOBODY)  # they finished or left: nothing more to draw
        if self.waiting_for is not None and board.session(self.waiting_for) is not None:
            self.watch(self.waiting_for)  # they arrived (or came back)
        if (text, pids) == self._shown:
            return
        self._shown = (text, pids)
        self._table.content = text
        options = (NOBODY, *pids)
        if tuple(self._dropdown.options) != options:
            self._dropdown.options = options
            self._dropdown.value = self.watched or NOBODY
        row = next((s for s in active if s.participant_id == self.watched), None)
        if row is not None:
            where = ", ".join(x for x in (row.phase, row.block, row.episode) if x)
            self._watching.content = f"Watching **{row.participant_id}**: {where}."

    def watch(self, pid: str) -> None:
        """Draw ``pid``'s game from now on (NOBODY: stop)."""
        if self.renderer is None or pid == self.watched:
            return
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        self.watched = None
        self._frame = self._terrain = None
        self._drawn = (None, None)
        self.renderer.set_bodies_visible(False)
        session = self.app.board.session(pid) if pid != NOBODY else None
        self.waiting_for = None
        if session is None:
            self._watching.content = self._not_watching(pid)
            if self._dropdown.value != NOBODY:
                self._dropdown.value = NOBODY
            self.client.flush()
            return
        self.watched = pid
        self._phase = session.view().phase
        self._unsubscribe = session.add_listener(lambda kind, p: self._listener(pid, kind, p))
        terrain = session.terrain()
        if terrain is not None:
            self._draw_terrain(terrain)
        if self._dropdown.value != pid:
            self._dropdown.value = pid
        self._watching.content = f"Watching **{pid}**."
        self._shown = ("", ())  # the next board writes the watched line
        log.info("monitor: connection %s watches %s", self.client.client_id, pid)

    def _not_watching(self, pid: str) -> str:
        """The watch line for ``pid`` without a session here: nobody, one not in session yet
        (followed once they are), or an ID this study does not have."""
        if pid == NOBODY:
            return "Watching nobody."
        if not self.app.board.knows(pid):
            return f"**No participant {html.escape(pid)}** in this study: watching nobody."
        self.waiting_for = pid
        return (
            f"Waiting for **{pid}**: not playing here now; their game shows as soon as their "
            "page is open."
        )

    def _listener(self, pid: str, kind: str, payload: object) -> None:
        """The watched session's threads (the game loop for frames): store and return."""
        if pid != self.watched:
            return  # a call already under way when the page switched
        if kind == "frame":
            self._frame = payload
        elif kind == "terrain":
            self._terrain = payload
        elif kind == "view":
            self._phase = payload.phase  # type: ignore[attr-defined]
        # No wake-up: waking the worker would hand it the GIL on the game loop's time (tens of
        # microseconds a frame); it looks for a new frame DRAW_EVERY_S by itself.

    def _draw_latest(self) -> None:
        if self.renderer is None or self.watched is None:
            return
        frame, terrain, phase = self._frame, self._terrain, self._phase
        last_frame, last_terrain = self._drawn
        self._drawn = (frame, terrain)
        if frame is last_frame:
            frame = None
        if terrain is not None and terrain is not last_terrain:
            self._draw_terrain(terrain)
        if phase not in (Phase.BREAK, Phase.PLAYING):
            self.renderer.set_bodies_visible(False)
            return
        if frame is not None:
            if frame.episode_key != self.renderer.terrain_key:
                session = self.app.board.session(self.watched)
                current = session.terrain() if session is not None else None
                if current is not None and current.episode_key == frame.episode_key:
                    self._draw_terrain(current)
            self.renderer.draw(frame.lander, frame.legs, frame.main_on, frame.side)
        if phase == Phase.BREAK:
            self.renderer.flames_off()  # after the episode's last frame, whatever it showed

    def _draw_terrain(self, terrain: Any) -> None:
        assert self.renderer is not None
        self.renderer.set_terrain(
            terrain.polyline, terrain.flag_x, terrain.pad_y, key=terrain.episode_key
        )

    def close(self) -> None:
        def stop() -> None:
            if self._unsubscribe is not None:
                self._unsubscribe()
                self._unsubscribe = None
            self.watched = None

        self.worker.close(last=stop)


class MonitorApp:
    """The monitor's viser server, a board refreshed about once a second, one page per client."""

    def __init__(
        self,
        registry: SessionRegistry | None,
        host: str = "127.0.0.1",
        port: int = 8090,
        *,
        secret: str | None = None,
        refresh_s: float = REFRESH_S,
        limits: GateLimits | None = None,
        board: Any = None,
    ):
        """``registry``: this process's sessions; or ``board``, a ``RemoteBoard`` of several
        processes (web/monitor_remote.py: ``refresh``, ``active``, ``today``, ``session``,
        ``knows``, ``stop``)."""
        self.secret = secret or new_secret()
        self.board = board if board is not None else StatusBoard(registry)
        self.refresh_s = refresh_s
        self.board.refresh()
        # The participant port's gate (web/gate.py): the size, rate and connection limits, the
        # Origin check (this machine's own pages and --monitor-host's); a page "admitted" once
        # its key matched. Its refusals cost this event loop only a handshake, so hostile
        # connections cannot take the GIL from the game loops for long.
        self.gate = Gate(limits or GateLimits(), OriginPolicy(host, None), name="monitor")
        with self.gate.installed():
            self.server = viser.ViserServer(host=host, port=port, label=TITLE, verbose=False)
        self.gate.bind(self.server)
        configure_server(self.server, PANEL_WIDTH_PX, "large")
        self.clients: dict[int, MonitorClient] = {}
        self.refusals = 0  # connections refused for no or a wrong key (each logged once)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._ticker = threading.Thread(target=self._tick, name="monitor-board", daemon=True)
        self._ticker.start()

    @property
    def port(self) -> int:
        return self.server.get_port()

    def url(self, watch: str | None = None) -> str:
        """The monitor's link, with its key (and a participant to watch first)."""
        w = f"&w={watch}" if watch else ""
        return f"http://{self.server.get_host()}:{self.port}/?k={self.secret}{w}"

    async def _connect(self, client: viser.ClientHandle) -> None:
        c = MonitorClient(self, client)
        with self._lock:
            self.clients[client.client_id] = c

    async def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            c = self.clients.pop(client.client_id, None)
        if c is not None:
            c.close()

    def _tick(self) -> None:
        while not self._stop.wait(self.refresh_s):
            try:
                self.board.refresh()
            except Exception:  # the board must outlive a bad folder
                log.exception("monitor: board refresh failed")
                continue
            with self._lock:
                clients = list(self.clients.values())
            for c in clients:
                if c.authorized:
                    c.post(c.show_board)

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            clients = list(self.clients.values())
        for c in clients:
            c.close()
        for c in clients:
            c.worker.join(timeout=5.0)
        self._ticker.join(timeout=5.0)
        self.server.stop()
        if hasattr(self.board, "stop"):
            self.board.stop()
