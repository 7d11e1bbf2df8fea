"""One monitor for the whole study: the rows and the games of other processes, read from their
feeds (``web/monitor_feed.py``), as one board the monitor page shows (``web/monitor.py``).

``RemoteBoard(feeds)`` is what ``StatusBoard`` is to one process (``refresh``, ``active``,
``today``, ``session``, ``knows``), for several: the entry of ``serve --workers N
--monitor-port`` gives it its workers' feeds (process ``a1``, ``a2``, ...), ``study-server
monitor`` the hosts' entries' (whose rows already name their processes). One poller thread per
feed asks for its rows every ``POLL_S`` and keeps the last answer, so a feed that is slow, dead or
hostile delays no other and never the page: its place in the table is a row saying what is wrong
(``problem``), and its participants' other rows stay as the log-reading boards of the others see
them (every worker of a host reads the whole data folder's logs).

Merging: the row of the process where a participant's session lives wins (``live``); elsewhere
they are known from their log alone. Every answer is checked field by field (a type, a length, a
count) before it becomes a row: one that does not fit is left out and counted in its feed's
problem; the page escapes every cell anyway.

Watching: ``session(pid)`` is a ``RemoteSession`` on the feed where ``pid`` lives, one per
participant however many pages watch them, with the calls the monitor page makes of a live
``Session`` (``view().phase``, ``terrain()``, ``add_listener``). Its thread reads the feed's
stream while someone listens, turns each line into the same ``Frame`` / ``Terrain`` the game loop
makes, and reconnects after ``RETRY_S`` if the stream breaks.
"""

from __future__ import annotations

import http.client
import json
import logging
import math
import threading
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any

from study_server.server.game_loop import Frame
from study_server.server.live_status import ParticipantStatus
from study_server.server.session import Phase, Terrain
from study_server.server.storage import PID_RE
from study_server.web.monitor_feed import HEARTBEAT_S, KEY_HEADER, ROWS_PATH, WATCH_PATH

log = logging.getLogger(__name__)

POLL_S = 1.0
TIMEOUT_S = 3.0  # a feed's answer (or a stream's silence: it beats every HEARTBEAT_S)
STALE_S = 5.0  # an answer older than this no longer stands for the process
RETRY_S = 1.0
MAX_ROWS_BYTES = 8 << 20  # about 20 000 rows: far above any study's day
MAX_LINE_BYTES = 1 << 20  # one stream line (a terrain is ~5 kB)
MAX_TEXT = 400  # a cell's characters
MAX_POINTS = 10_000  # a terrain's polyline


class FeedError(Exception):
    """What is wrong with a feed, in a few words for its row."""


@dataclass
class Feed:
    """One process (or host) to read: its name in the table, where it answers, its key."""

    name: str  # a1 (a worker), a (a host's entry)
    address: Callable[[], str | None]  # host:port, None while it has none (a worker starting)
    key: str


def get(address: str, path: str, key: str, timeout: float = TIMEOUT_S):
    """(connection, response) of one request to a feed; FeedError when it does not answer."""
    host, _, port = address.rpartition(":")
    conn = http.client.HTTPConnection(host.strip("[]"), int(port), timeout=timeout)
    try:
        conn.request("GET", path, headers={KEY_HEADER: key})
        resp = conn.getresponse()
    except (OSError, http.client.HTTPException) as e:
        conn.close()
        raise FeedError(f"not answering ({type(e).__name__}: {e})"[:MAX_TEXT]) from None
    if resp.status != 200:
        conn.close()
        why = " (wrong key)" if resp.status == 403 else ""
        raise FeedError(f"answered HTTP {resp.status}{why}")
    return conn, resp


# ---------------------------------------------------------------- checking what a feed says

_TYPES = {f.name: f.type for f in fields(ParticipantStatus)}


def _value(name: str, kind: str, v: object) -> object:
    if kind == "str":
        if not isinstance(v, str):
            raise ValueError(name)
        return v[:MAX_TEXT]
    if kind == "bool":
        if not isinstance(v, bool):
            raise ValueError(name)
        return v
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 1 << 31:
            raise ValueError(name)
        return v
    # float | None, str | None
    if v is None:
        return None
    if kind.startswith("str"):
        return _value(name, "str", v)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(name)
    return float(v)


def row_from(d: object) -> ParticipantStatus:
    """One row as a feed sent it, checked; ValueError naming the first field that does not fit."""
    if not isinstance(d, dict):
        raise ValueError("not an object")
    out = {}
    for name, kind in _TYPES.items():
        if name in d:
            out[name] = _value(name, str(kind), d[name])
    if "participant_id" not in out or "phase" not in out or "live" not in out:
        raise ValueError("participant_id, phase or live missing")
    if out["participant_id"] and not PID_RE.fullmatch(out["participant_id"]):
        raise ValueError("participant_id")
    return ParticipantStatus(**out)


def _floats(v: object, n: int) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        raise ValueError("shape")
    out = tuple(float(x) for x in v if isinstance(x, int | float) and not isinstance(x, bool))
    if len(out) != n or not all(math.isfinite(x) for x in out):
        raise ValueError("numbers")
    return out


def frame_from(d: object) -> Frame:
    if not isinstance(d, dict) or not isinstance(d.get("episode_key"), str):
        raise ValueError("frame")
    legs = d.get("legs")
    if not isinstance(legs, list) or len(legs) != 2:
        raise ValueError("legs")
    side, step, keys = d.get("side"), d.get("step"), d.get("keys")
    if not all(isinstance(x, int) and not isinstance(x, bool) for x in (side, step, keys)):
        raise ValueError("side, step or keys")
    return Frame(
        d["episode_key"][:MAX_TEXT], int(step), _floats(d.get("lander"), 3),  # type: ignore[arg-type]
        (_floats(legs[0], 3), _floats(legs[1], 3)), bool(d.get("main_on")), int(side), int(keys),  # type: ignore[arg-type]
    )  # fmt: skip


def terrain_from(d: object) -> Terrain:
    if not isinstance(d, dict) or not isinstance(d.get("episode_key"), str):
        raise ValueError("terrain")
    line = d.get("polyline")
    if not isinstance(line, list) or not 2 <= len(line) <= MAX_POINTS:
        raise ValueError("polyline")
    pad = _floats([d.get("pad_y")], 1)[0]
    points = tuple(_floats(p, 2) for p in line)
    return Terrain(d["episode_key"][:MAX_TEXT], points, _floats(d.get("flag_x"), 2), pad)  # type: ignore[arg-type]


# ---------------------------------------------------------------- watching a remote session


@dataclass(frozen=True)
class RemoteView:
    phase: Phase | str


class RemoteSession:
    """``pid``'s game on ``feed``, as a live ``Session``'s listeners see it."""

    def __init__(self, feed: Feed, pid: str, phase: str):
        self.feed, self.pid = feed, pid
        self._view = RemoteView(phase)
        self._terrain: Terrain | None = None
        self._listeners: list[Callable[[str, object], None]] = []
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.problem = ""  # the stream's last trouble, "" while it flows
        self.frames = 0  # frames received

    def view(self) -> RemoteView:
        return self._view

    def terrain(self) -> Terrain | None:
        return self._terrain

    def add_listener(self, fn: Callable[[str, object], None]) -> Callable[[], None]:
        with self._lock:
            self._listeners.append(fn)
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(
                    target=self._read, name=f"monitor-watch-{self.pid}", daemon=True
                )
                self._thread.start()

        def unsubscribe() -> None:
            with self._lock:
                if fn in self._listeners:
                    self._listeners.remove(fn)

        return unsubscribe

    def _wanted(self) -> list[Callable[[str, object], None]]:
        with self._lock:
            return list(self._listeners)

    def _read(self) -> None:
        while self._wanted():
            try:
                self._stream()
            except (FeedError, OSError, http.client.HTTPException, ValueError) as e:
                self.problem = str(e)[:MAX_TEXT] or type(e).__name__
            if self._wanted():
                time.sleep(RETRY_S)

    def _stream(self) -> None:
        address = self.feed.address()
        if address is None:
            raise FeedError("not started")
        query = urllib.parse.urlencode({"pid": self.pid})
        conn, resp = get(address, f"{WATCH_PATH}?{query}", self.feed.key, 3 * HEARTBEAT_S)
        try:
            while listeners := self._wanted():
                line = resp.readline(MAX_LINE_BYTES + 1)
                if not line:
                    raise FeedError("the stream ended")
                if len(line) > MAX_LINE_BYTES:
                    raise FeedError("a line too long")
                message = json.loads(line)
                if not isinstance(message, dict):
                    raise ValueError("a line that is not an object")
                self.problem = ""
                for kind, payload in self._decode(message):
                    for fn in listeners:
                        fn(kind, payload)
        finally:
            conn.close()

    def _decode(self, m: dict) -> list[tuple[str, object]]:
        out: list[tuple[str, object]] = []
        if "phase" in m:
            phase = m["phase"]
            if not isinstance(phase, str) or phase not in Phase.__members__.values():
                raise ValueError("phase")
            self._view = RemoteView(Phase(phase))
            out.append(("view", self._view))
        if "terrain" in m:
            self._terrain = terrain_from(m["terrain"])
            out.append(("terrain", self._terrain))
        if "frame" in m:
            out.append(("frame", frame_from(m["frame"])))
            self.frames += 1
        return out


# ---------------------------------------------------------------- the board


@dataclass
class _Answer:
    t: float = 0.0  # monotonic time of the last good answer
    active: list[ParticipantStatus] | None = None
    today: list[ParticipantStatus] | None = None
    problem: str = "not answered yet"
    left_out: int = 0  # rows of the last answer that did not fit


class RemoteBoard:
    """The rows of ``feeds``, merged; refreshed by each feed's poller thread."""

    def __init__(self, feeds: list[Feed], *, knows: Callable[[str], bool] | None = None,
                 poll_s: float = POLL_S):  # fmt: skip
        self.feeds = feeds
        self._knows = knows
        self.poll_s = poll_s
        self._answers = {f.name: _Answer() for f in feeds}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._active: list[ParticipantStatus] = []
        self._today: list[ParticipantStatus] = []
        self._where: dict[str, Feed] = {}  # an active participant's live process
        self._served_by: dict[str, str] = {}  # the process a participant was last live on
        self._watches: dict[tuple[str, str], RemoteSession] = {}
        self._pollers = [
            threading.Thread(target=self._poll, args=(f,), name=f"monitor-feed-{f.name}",
                             daemon=True) for f in feeds
        ]  # fmt: skip
        for t in self._pollers:
            t.start()

    def _poll(self, feed: Feed) -> None:
        while True:
            self._ask(feed)
            if self._stop.wait(self.poll_s):
                return

    def _ask(self, feed: Feed) -> None:
        answer = self._answers[feed.name]
        try:
            address = feed.address()
            if address is None:
                raise FeedError("starting")
            conn, resp = get(address, ROWS_PATH, feed.key)
            try:
                body = resp.read(MAX_ROWS_BYTES + 1)
            finally:
                conn.close()
            if len(body) > MAX_ROWS_BYTES:
                raise FeedError("an answer too big")
            try:
                data = json.loads(body)
                lists = [data[k] for k in ("active", "today")]
                assert all(isinstance(x, list) for x in lists)
            except (ValueError, KeyError, TypeError, AssertionError):
                raise FeedError("an answer that is not the monitor's rows") from None
            rows, left_out = [], 0
            for items in lists:
                rows.append([])
                for item in items:
                    try:
                        rows[-1].append(row_from(item))
                    except (ValueError, TypeError):
                        left_out += 1
            with self._lock:
                answer.t, answer.active, answer.today = time.monotonic(), rows[0], rows[1]
                answer.problem, answer.left_out = "", left_out
        except (FeedError, OSError, ValueError, http.client.HTTPException) as e:
            with self._lock:
                answer.problem = str(e)[:MAX_TEXT] or type(e).__name__

    def refresh(self, now: float | None = None) -> tuple[list[ParticipantStatus], ...]:
        """Merge the feeds' last answers; returns (active, today) as ``StatusBoard.refresh``."""
        mono = time.monotonic()
        problems, active, today, where = [], {}, {}, {}
        with self._lock:
            answers = [(f, self._answers[f.name]) for f in self.feeds]
            for feed, a in answers:
                fresh = a.active is not None and mono - a.t <= STALE_S
                why = a.problem or ("" if fresh else f"no answer for {mono - a.t:.0f} s")
                if a.left_out:
                    why = (why + "; " if why else "") + f"{a.left_out} rows not understood"
                if why:
                    problems.append(ParticipantStatus("", "", live=True, process=feed.name,
                                                      problem=why))  # fmt: skip
                if not fresh:
                    continue
                for s in a.active or []:
                    if s.participant_id and s.live:
                        process = s.process or feed.name
                        self._served_by[s.participant_id] = process
                        active[s.participant_id] = replace(s, process=process)
                        where[s.participant_id] = feed
                for s in a.active or []:
                    if not s.participant_id and s.problem:  # a host's entry: one of its own
                        problems.append(replace(s, process=s.process or feed.name))
                for rows, into in ((a.active or [], active), (a.today or [], today)):
                    for s in rows:
                        pid = s.participant_id
                        if not pid or pid in active and active[pid].live:
                            continue
                        process = s.process or self._served_by.get(pid, "")
                        # The row of the process that served them, if it answered: its last
                        # view of them (the block, the episode), not a log-only one.
                        if pid not in into or process == feed.name or not into[pid].block:
                            into[pid] = replace(s, process=process)
            for pid in active:
                today.pop(pid, None)
            self._active = problems + [active[p] for p in sorted(active)]
            self._today = [today[p] for p in sorted(today)]
            self._where = where
            for key in [k for k in self._watches if where.get(k[0]) is not self._feed(k[1])]:
                del self._watches[key]  # they left that process: a new watch if they return
            return list(self._active), list(self._today)

    def _feed(self, name: str) -> Feed | None:
        return next((f for f in self.feeds if f.name == name), None)

    def active(self) -> list[ParticipantStatus]:
        with self._lock:
            return list(self._active)

    def today(self) -> list[ParticipantStatus]:
        with self._lock:
            return list(self._today)

    def session(self, pid: str) -> RemoteSession | None:
        """The game of an active participant, on the process where they live (None: nowhere)."""
        with self._lock:
            feed = self._where.get(pid)
            if feed is None:
                return None
            row = next(s for s in self._active if s.participant_id == pid)
            key = (pid, feed.name)
            if key not in self._watches:
                self._watches[key] = RemoteSession(feed, pid, row.phase)
            return self._watches[key]

    def knows(self, pid: str) -> bool:
        """Whether ``pid`` may be a participant of the study (a watch link waits for them)."""
        if not PID_RE.fullmatch(pid):
            return False
        return self._knows(pid) if self._knows is not None else True

    def stop(self) -> None:
        self._stop.set()
        for t in self._pollers:
            t.join(timeout=TIMEOUT_S + 1)


def knows_in(store: Any) -> Callable[[str], bool]:
    """``knows`` for the boards of a host's data folder (``ParticipantStore``)."""
    return lambda pid: store.dir(pid).is_dir()
