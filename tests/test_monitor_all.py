"""One monitor for the whole study (web/monitor_feed.py, web/monitor_remote.py): the rows and the
games of other processes read from their feeds, over real HTTP on loopback.

Two real registries on one data folder stand for two workers of ``serve --workers 2`` (each its
own sessions, both reading every log), each with its real ``FeedServer``; a ``RemoteBoard`` over
them is the entry's; a ``FeedServer`` on that board and a ``RemoteBoard`` over it are a host's
entry and ``study-server monitor``. Beside them, feeds that are dead, silent, refuse the key or
answer nonsense: each is a row saying so, and the others' rows are unharmed. (The whole of
``serve --workers 2 --monitor-port`` in a browser: tests/test_worker_restart.py; hosts in
network namespaces: tests/test_hosts.py.)
"""

from __future__ import annotations

import http.server
import json
import socket
import threading

import numpy as np
import pytest
from helpers import free_port, shipped_smoke, wait_for

from study_server.copilot.full_pilot import make_pilot
from study_server.experimenter.bot import drive
from study_server.paths import FULL_PILOT
from study_server.server.game_loop import Frame, PilotKeys
from study_server.server.live_status import StatusBoard
from study_server.server.registry import SessionRegistry
from study_server.server.storage import ParticipantStore
from study_server.web import monitor_remote
from study_server.web.monitor import table_html
from study_server.web.monitor_feed import FeedServer
from study_server.web.monitor_remote import Feed, RemoteBoard, knows_in

KEY = "k" * 32


class _Hostile(http.server.BaseHTTPRequestHandler):
    """A feed that answers whatever its server's ``body`` is."""

    def do_GET(self):  # noqa: N802
        body = self.server.body  # type: ignore[attr-defined]
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


def _hostile(body: bytes) -> http.server.ThreadingHTTPServer:
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Hostile)
    httpd.body = body  # type: ignore[attr-defined]
    httpd.daemon_threads = True
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    return httpd


def _at(server) -> str:
    return f"127.0.0.1:{server.server_address[1]}"


def _row(board, pid):
    return next((s for s in board.active() if s.participant_id == pid), None)


def test_one_board_of_every_process_and_the_game_of_anyone(tmp_path, monkeypatch):
    # An answer over the bound, without reading 8 MB five times a second on a loaded machine.
    monkeypatch.setattr(monitor_remote, "MAX_ROWS_BYTES", 64 << 10)
    protocol = shipped_smoke()
    store = ParticipantStore(tmp_path)
    people = [store.create(protocol) for _ in range(2)]
    registries = [SessionRegistry(store, protocol) for _ in range(2)]
    servers, boards, stops = [], [], []
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen()  # accepts, never answers
    try:
        workers = [FeedServer(StatusBoard(r), "127.0.0.1", 0, KEY) for r in registries]
        servers += workers
        good_row = {"participant_id": "P009", "phase": "break", "live": True}
        hostile = {
            "junk": _hostile(b"<html>not the rows</html>"),
            "rows": _hostile(json.dumps({"active": [good_row, {"participant_id": "<x>",
                             "phase": 1, "live": True}, "nonsense"], "today": []}).encode()),
            "huge": _hostile(b'{"active": [' + b" " * (100 << 10) + b"], []}"),
        }  # fmt: skip
        servers += hostile.values()
        wrong_key = FeedServer(StatusBoard(registries[0]), "127.0.0.1", 0, "w" * 32)
        servers.append(wrong_key)
        feeds = [Feed(f"a{i + 1}", lambda w=w: w.address, KEY) for i, w in enumerate(workers)]
        feeds += [Feed(n, lambda s=s: _at(s), KEY) for n, s in hostile.items()]
        feeds += [
            Feed("key", lambda: wrong_key.address, KEY),
            Feed("dead", lambda: f"127.0.0.1:{free_port()}", KEY),
            Feed("silent", lambda: f"127.0.0.1:{silent.getsockname()[1]}", KEY),
            Feed("starting", lambda: None, KEY),
        ]
        entry = RemoteBoard(feeds, knows=knows_in(store), poll_s=0.2)
        boards.append(entry)
        # P001 on the first worker, P002 on the second, each in a break.
        sessions = []
        for registry, (_, token) in zip(registries, people, strict=True):
            s = registry.get(token, keys=PilotKeys(make_pilot("noop", FULL_PILOT, 0)))
            s.accept_consent()
            s.finish_instructions()
            sessions.append(s)
        p1, p2 = (r.id for r, _ in people)

        def shown():
            entry.refresh()
            rows = [_row(entry, p) for p in (p1, p2)]
            return rows if all(r is not None and r.live for r in rows) else None

        r1, r2 = wait_for(shown, 30, "both workers' participants")
        assert (r1.process, r1.phase, r2.process, r2.phase) == ("a1", "break", "a2", "break")
        assert r2.block == "Practice" and not r2.released  # the live row, not a log's
        # Each bad feed is one row saying what is wrong (the silent one past its timeout).
        problems = wait_for(
            lambda: (p := {s.process: s.problem for s in entry.refresh()[0] if s.problem})
            and len(p) == 7 and "yet" not in p["silent"] and p, 30, "a row for each bad feed",
        )  # fmt: skip
        assert "not the monitor's rows" in problems["junk"]
        assert problems["rows"] == "2 rows not understood"  # P009 alone was kept
        assert _row(entry, "P009").process == "rows"
        assert problems["huge"] == "an answer too big"
        assert problems["key"] == "answered HTTP 403 (wrong key)" and wrong_key.refused >= 1
        assert problems["dead"].startswith("not answering (ConnectionRefusedError")
        assert problems["silent"].startswith("not answering (TimeoutError")
        assert problems["starting"] == "starting"
        html = table_html(entry.active(), "In session", "active")
        assert "<x>" not in html and "dead: not answering" in html
        assert entry.knows(p2) and not entry.knows("P777") and not entry.knows("../x")

        # A host's entry feed over that board, and the front's monitor over it: the rows keep
        # their processes, a bad feed of the host is a row of the front's table too.
        host = FeedServer(entry, "127.0.0.1", 0, KEY)
        servers.append(host)
        front = RemoteBoard([Feed("a", lambda: host.address, KEY)], poll_s=0.2)
        boards.append(front)
        wait_for(lambda: front.refresh() and _row(front, p2) and _row(front, p2).live, 30,
                 "the host's rows at the front")  # fmt: skip
        assert (_row(front, p1).process, _row(front, p2).process) == ("a1", "a2")
        assert any(s.process == "dead" and s.problem for s in front.active())

        # Watching P002 from the front: through the host's entry to the second worker, where
        # their game plays; the frames arrive as the game loop made them.
        frames: list[Frame] = []
        phases: list[str] = []

        def listen(kind, payload):
            if kind == "frame":
                frames.append(payload)
            elif kind == "view":
                phases.append(str(payload.phase))

        watch = front.session(p2)
        assert watch is front.session(p2) and front.session("P777") is None
        unsubscribe = watch.add_listener(listen)
        wait_for(lambda: phases and watch.terrain(), 30, "the phase and the terrain")
        assert watch.terrain().episode_key.startswith("b0e01")
        stop = threading.Event()
        stops.append(stop)
        bot = threading.Thread(target=drive, args=(sessions[1], np.random.default_rng(0), 60,
                                                   stop), daemon=True)  # fmt: skip
        bot.start()
        wait_for(lambda: len(frames) >= 10, 60, "the watched game's frames")
        assert "playing" in phases
        assert len({f.lander for f in frames}) > 1, "the lander did not move"
        assert all(f.episode_key == frames[0].episode_key for f in frames[:5])
        unsubscribe()
        stop.set()
        bot.join(60)
    finally:
        for stop in stops:
            stop.set()
        for b in boards:
            b.stop()
        for s in servers:
            if isinstance(s, FeedServer):
                s.stop()
            else:
                s.shutdown()
                s.server_close()
        silent.close()
        for r in registries:
            r.close_all()


@pytest.mark.parametrize("path", ["/rows", "/watch?pid=P001", "/other"])
def test_a_feed_gives_nothing_without_its_key(tmp_path, path):
    import http.client

    protocol = shipped_smoke()
    store = ParticipantStore(tmp_path)
    _, token = store.create(protocol)
    registry = SessionRegistry(store, protocol)
    feed = FeedServer(StatusBoard(registry), "127.0.0.1", 0, KEY)
    try:
        registry.get(token)
        for headers in ({}, {"X-Monitor-Key": "k" * 31}, {"X-Monitor-Key": KEY + "x"}):
            conn = http.client.HTTPConnection("127.0.0.1", int(feed.address.rsplit(":")[1]))
            conn.request("GET", path, headers=headers)
            resp = conn.getresponse()
            body = resp.read()
            conn.close()
            assert resp.status == (404 if path == "/other" else 403) and b"P001" not in body
    finally:
        feed.stop()
        registry.close_all()
