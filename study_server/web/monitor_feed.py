"""The monitor's feed: one board's rows and a watched participant's game over HTTP, for a monitor
in another process (``web/monitor_remote.py``): the entry of ``serve --workers N --monitor-port``
reads each worker's, and ``study-server monitor`` each host's entry.

Why a feed rather than the monitor in every process: the live sessions are objects of the worker
that serves them (docs/architecture.md, "The experimenter's monitor"), so each worker answers for
its own, and the one monitor page the experimenter opens merges them. The feed carries what the
monitor's page would show and no more: the rows (``ParticipantStatus``, never a code or a
recruiting ID), and, for one participant asked for, their phase, the terrain and the frames of
their game. It writes nothing.

Access: every request carries the feed's key (``KEY_HEADER``), compared in constant time. A worker's
feed listens on loopback with a key its entry drew at start and gave it in its environment
(``FEED_KEY_ENV``: not on a command line, which any user of the machine can read); a host's entry
answers on ``--monitor-host`` with the key of ``--monitor-key-file``, the file the front's
``study-server monitor`` reads too.

Watching: ``GET /watch?pid=P`` holds the connection and sends one JSON line per change: the phase,
the terrain, and the latest frame at most every ``SEND_EVERY_S`` (a listener on the session only
stores the latest, as the monitor page's does: the game loop never waits for a reader), and an
empty line's worth of ``{}`` every ``HEARTBEAT_S`` so that a reader that went away is noticed and
a reader knows the stream is alive.
"""

from __future__ import annotations

import dataclasses
import hmac
import http.server
import json
import logging
import os
import secrets
import threading
import time
import urllib.parse
from pathlib import Path
from typing import Any

from study_server.server.game_loop import Frame
from study_server.server.live_status import ParticipantStatus
from study_server.server.session import Terrain

log = logging.getLogger(__name__)

KEY_HEADER = "X-Monitor-Key"
FEED_KEY_ENV = "STUDY_SERVER_FEED_KEY"  # a worker's feed key, from its entry
FEED_LINE = "Monitor feed: "  # a worker's output names its feed's address after it
ROWS_PATH, WATCH_PATH = "/rows", "/watch"
SEND_EVERY_S = 0.02  # the game's 50 Hz: a newer frame is sent at most this often
HEARTBEAT_S = 1.0
MAX_STREAMS = 16  # watch connections at once (each holds a thread)


def new_key() -> str:
    return secrets.token_urlsafe(24)


def read_key(path: Path, *, create: bool = False) -> str:
    """The key in ``path`` (``create``: a new random one written there, readable by its owner
    alone, when there is none); SystemExit with the one-line reason otherwise."""
    if create and not path.exists():
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(new_key() + "\n")
        print(f"A new monitor key in {path}: copy this file to every host.", flush=True)
    try:
        key = path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as e:
        raise SystemExit(f"error: monitor key file {path}: {e}") from None
    if len(key) < 16:
        raise SystemExit(f"error: monitor key file {path}: holds no key of 16 characters or more")
    return key


# ---------------------------------------------------------------- the wire format


def row_json(s: ParticipantStatus) -> dict:
    return dataclasses.asdict(s)


def frame_json(f: Frame) -> dict:
    return {"episode_key": f.episode_key, "step": f.step, "lander": f.lander, "legs": f.legs,
            "main_on": f.main_on, "side": f.side, "keys": f.keys}  # fmt: skip


def terrain_json(t: Terrain) -> dict:
    return {"episode_key": t.episode_key, "polyline": t.polyline, "flag_x": t.flag_x,
            "pad_y": t.pad_y}  # fmt: skip


# ---------------------------------------------------------------- the server


class FeedServer:
    """``board``'s rows and watch streams at ``host:port`` (0: a free one) for ``key``'s holders.

    ``board``: a ``StatusBoard`` of its own or a ``RemoteBoard`` (``refresh``, ``active``,
    ``today``, ``session``), refreshed at each rows request: a worker's board has no other
    reader, and a host's entry may have no monitor page that would."""

    def __init__(self, board: Any, host: str, port: int, key: str):
        self.board, self.key = board, key
        self._lock = threading.Lock()
        self._streams = threading.BoundedSemaphore(MAX_STREAMS)
        self._stop = threading.Event()
        self.refused = 0
        try:
            self.httpd = http.server.ThreadingHTTPServer((host, port), _handler(self))
        except OSError as e:
            raise SystemExit(f"error: monitor feed on {host}:{port}: {e.strerror}") from None
        self.httpd.daemon_threads = True
        threading.Thread(target=self.httpd.serve_forever, name="monitor-feed", daemon=True).start()

    @property
    def address(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"

    def allowed(self, key: str | None) -> bool:
        ok = key is not None and hmac.compare_digest(key.encode(), self.key.encode())
        if not ok:
            with self._lock:
                self.refused += 1
                if self.refused == 1 or self.refused % 100 == 0:
                    log.warning("monitor feed: %d requests refused (no or a wrong key)",
                                self.refused)  # fmt: skip
        return ok

    def rows(self) -> bytes:
        with self._lock:
            self.board.refresh()
            active, today = self.board.active(), self.board.today()
        body = {"active": [row_json(s) for s in active], "today": [row_json(s) for s in today]}
        return json.dumps(body).encode()

    def stream(self, pid: str, write: Any) -> None:
        """Send ``pid``'s game to ``write`` until it fails, they leave the board or we stop."""
        session = self.board.session(pid)
        if session is None:
            return
        latest: dict[str, Any] = {}  # kind -> payload, replaced by the listener alone

        def listener(kind: str, payload: object) -> None:
            latest[kind] = payload  # one store: the game loop's thread never waits here

        unsubscribe = session.add_listener(listener)
        try:
            terrain = session.terrain()
            write({"phase": str(session.view().phase)})
            if terrain is not None:
                write({"terrain": terrain_json(terrain)})
            sent: dict[str, Any] = {}
            beat = time.monotonic()
            while not self._stop.wait(SEND_EVERY_S):
                if self.board.session(pid) is not session:
                    return  # they finished or left this process
                for kind in ("view", "terrain", "frame"):
                    payload = latest.get(kind)
                    if payload is None or payload is sent.get(kind):
                        continue
                    sent[kind] = payload
                    if kind == "view":
                        write({"phase": str(payload.phase)})  # type: ignore[attr-defined]
                    elif kind == "terrain":
                        write({"terrain": terrain_json(payload)})  # type: ignore[arg-type]
                    else:
                        write({"frame": frame_json(payload)})  # type: ignore[arg-type]
                    beat = time.monotonic()
                if time.monotonic() - beat >= HEARTBEAT_S:
                    write({})
                    beat = time.monotonic()
        finally:
            unsubscribe()

    def stop(self) -> None:
        self._stop.set()
        self.httpd.shutdown()
        self.httpd.server_close()


def _handler(feed: FeedServer) -> type[http.server.BaseHTTPRequestHandler]:
    class Feed(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            url = urllib.parse.urlsplit(self.path)
            if url.path not in (ROWS_PATH, WATCH_PATH):
                self.send_error(404)
                return
            if not feed.allowed(self.headers.get(KEY_HEADER)):
                self.send_error(403)
                return
            if url.path == ROWS_PATH:
                body = feed.rows()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
                return
            pid = urllib.parse.parse_qs(url.query).get("pid", [""])[0][:64]
            if feed.board.session(pid) is None:
                self.send_error(404)
                return
            if not feed._streams.acquire(blocking=False):
                self.send_error(503)
                return
            try:
                self.send_response(200)
                self.send_header("Content-Type", "application/x-ndjson")
                self.end_headers()

                def write(obj: dict) -> None:
                    self.wfile.write(json.dumps(obj).encode() + b"\n")
                    self.wfile.flush()

                feed.stream(pid, write)
            except OSError:
                pass  # the reader went away
            finally:
                feed._streams.release()

        def log_message(self, format: str, *args: Any) -> None:
            pass  # a request a second per reader is no news; refusals are counted

    return Feed
