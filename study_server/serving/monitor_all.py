"""One monitor for the whole study (docs/deployment.md, "One monitor for the whole study"): where
``serve`` starts the feeds and the monitor of several processes, and ``study-server monitor``,
the monitor of several hosts.

- ``serve --workers N --monitor-port P``: the entry draws a feed key and gives it to each worker
  in its environment; each worker answers with its rows and games on a loopback port of its own
  (``web/monitor_feed.py``), whose address it prints after ``FEED_LINE``; the entry's monitor
  page (``web/monitor.py``) shows them all through a ``RemoteBoard`` (``web/monitor_remote.py``),
  its process column naming each worker as the front routes it (``a1``, ``a2``: routes.py).
- ``serve --host-id a ... --monitor-feed-port F --monitor-key-file K``: the host's entry also
  answers ``study-server monitor`` on ``--monitor-host``, with the merged rows of its workers and
  their games relayed, for the holders of the key in K.
- ``study-server monitor --hosts a=10.0.0.2:F b=10.0.0.3:F --key-file K``: the monitor page of
  every host's participants, on the front or the experimenter's machine. A host that does not
  answer is a row saying so; the others go on.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from study_server.server.live_status import StatusBoard
from study_server.serving.routes import DEFAULT_HOST_ID, host_ports, process_name
from study_server.web.monitor_feed import FEED_KEY_ENV, FEED_LINE, FeedServer, new_key, read_key
from study_server.web.monitor_remote import Feed, RemoteBoard, knows_in
from study_server.web.stop_signal import StopSignal

# The entry's own options: a worker runs its feed on loopback, never a monitor or a public feed.
ENTRY_MONITOR = ("monitor_port", "monitor_host", "monitor_feed_port", "monitor_key_file")


def check(cfg: Any) -> None:
    """The monitor's options of ``serve`` (a ``ServeConfig``), or SystemExit with the reason."""
    if cfg.monitor_feed_port is not None and cfg.monitor_key_file is None:
        raise SystemExit("error: --monitor-feed-port needs --monitor-key-file (the key of the "
                         "study-server monitor that reads it)")  # fmt: skip
    if cfg.monitor_key_file is not None:
        read_key(cfg.monitor_key_file)  # a missing or empty file stops the start, before workers


def feed_key_for_workers(cfg: Any) -> dict[str, str]:
    """The environment that makes each worker of ``cfg``'s entry answer its monitor."""
    wanted = cfg.monitor_port is not None or cfg.monitor_feed_port is not None
    return {FEED_KEY_ENV: new_key()} if wanted else {}


def process_feeds(cfg: Any, registry: Any) -> list[FeedServer]:
    """A single serving process's feeds: a worker's for its entry (on loopback, the key from
    its environment), and ``--monitor-feed-port``'s when one ``serve`` is the whole host."""
    feeds = []
    key = os.environ.get(FEED_KEY_ENV)
    if key:
        feeds.append(FeedServer(StatusBoard(registry), "127.0.0.1", 0, key))
        print(f"{FEED_LINE}{feeds[-1].address}", flush=True)
    if cfg.monitor_feed_port is not None:
        own = read_key(cfg.monitor_key_file)
        feeds.append(FeedServer(StatusBoard(registry), cfg.monitor_host, cfg.monitor_feed_port,
                                own))  # fmt: skip
        print(f"Monitor feed, for study-server monitor: {feeds[-1].address}", flush=True)
    return feeds


class EntryMonitor:
    """The monitor of an entry's workers (``web.workers.Worker``: ``index``, ``feed``), and its
    feed for ``study-server monitor``."""

    def __init__(self, cfg: Any, workers: list[Any], store: Any, env: dict[str, str]):
        from study_server.web.monitor import MonitorApp

        self.monitor: Any = None
        self.feed: FeedServer | None = None
        if not env:
            self.board = None
            return
        host_id = cfg.shard.host_id or DEFAULT_HOST_ID
        key = env[FEED_KEY_ENV]
        feeds = [Feed(process_name(host_id, w.index), lambda w=w: w.feed, key) for w in workers]
        self.board = RemoteBoard(feeds, knows=knows_in(store))
        try:
            if cfg.monitor_feed_port is not None:
                self.feed = FeedServer(self.board, cfg.monitor_host, cfg.monitor_feed_port,
                                       read_key(cfg.monitor_key_file))  # fmt: skip
            if cfg.monitor_port is not None:
                self.monitor = MonitorApp(None, cfg.monitor_host, cfg.monitor_port,
                                          limits=cfg.limits, board=self.board)  # fmt: skip
        except BaseException:
            self.stop()
            raise

    def announce(self) -> str:
        lines = []
        if self.monitor is not None:
            lines.append(f"Monitor, for the experimenter only: {self.monitor.url()}\n")
        if self.feed is not None:
            lines.append(f"Monitor feed, for study-server monitor: {self.feed.address}\n")
        return "".join(lines)

    def stop(self) -> None:
        if self.feed is not None:
            self.feed.stop()
        if self.monitor is not None:
            self.monitor.stop()  # stops the board too
        elif self.board is not None:
            self.board.stop()


@dataclass
class MonitorConfig:
    """The experimenter's live monitor of a study served from several hosts: every host's
    participants in one table, and the game of any of them (docs/deployment.md)."""

    hosts: tuple[str, ...]
    """Each host's monitor feed, NAME=ADDRESS:PORT (its serve --host-id, --monitor-host and
    --monitor-feed-port)."""
    key_file: Path
    """The feeds' key, the file every host's serve --monitor-key-file names (made here, with a
    random key readable by its owner alone, if it does not exist: copy it to each host)."""
    port: int = 8090
    """Port of the monitor page."""
    host: str = "127.0.0.1"
    """Address of the monitor page (loopback: open it through an ssh tunnel)."""

    def board(self) -> RemoteBoard:
        """The board of every host's feed (SystemExit with the reason for a bad --hosts)."""
        feeds = host_ports(self.hosts, "FEED_PORT")
        key = read_key(self.key_file, create=True)
        return RemoteBoard([Feed(n, lambda a=a: a, key) for n, a in feeds])

    def run(self) -> None:
        import logging

        from study_server.web.gate import GateLimits
        from study_server.web.monitor import MonitorApp

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
        board = self.board()
        stop = StopSignal()
        monitor = MonitorApp(None, self.host, self.port, limits=GateLimits(), board=board)
        try:
            names = ", ".join(f.name for f in board.feeds)
            print(f"Monitor of hosts {names}, for the experimenter only: "
                  f"{monitor.url()}\nCtrl-C stops.", flush=True)  # fmt: skip
            stop.wait()
        finally:
            monitor.stop()
