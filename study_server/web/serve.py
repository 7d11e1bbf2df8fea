"""`study-server serve`: its settings (``ServeConfig``, the command line) and the start of the
serving process: the checks that refuse a start in one line (address, protocol, lock, free
space), the participant app (``web/app.py``) or its ``--workers`` (``web/workers.py``), the
background jobs, the links printed, the monitor (``web/monitor.py``), and the stop.
"""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from study_server.experimenter.lock import check_lock
from study_server.paths import DATA, STUDY_PROTOCOL
from study_server.server.protocol import ProtocolError, checks_help, load_protocol
from study_server.server.recruitment import STUDY_PARAM
from study_server.server.registry import RELEASE_AFTER_S
from study_server.server.serve_address import record as record_serve_address
from study_server.server.storage import ParticipantStore
from study_server.serving.host import HostOptions
from study_server.serving.metrics_endpoint import MetricsOptions
from study_server.web.app import StudyApp
from study_server.web.gate import GateLimits, check_serve_address, exposure
from study_server.web.stop_signal import StopSignal
from study_server.writes import free_space_problem

DEFAULT_PROTOCOL = STUDY_PROTOCOL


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
    """Address of the monitor (and of --monitor-feed-port); any other than loopback lets other
    machines in (they still need the link's secret, or the feed's key)."""
    monitor_feed_port: int | None = None
    """On a host of several: also answer `study-server monitor` (on the front or the
    experimenter's machine) on this port, at --monitor-host: this host's participants and their
    games, for the holders of --monitor-key-file's key (docs/deployment.md)."""
    monitor_key_file: Path | None = None
    """The key of --monitor-feed-port, the same file `study-server monitor --key-file` reads (it
    makes one; copy it to each host)."""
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
    open_link_per_address: int = 5
    """... and at most this many in any hour from one client address (behind the TLS proxy, the
    X-Forwarded-For one; this machine's own pages are not limited), so that one source cannot
    starve the rest. All three hold for the whole study: every process serving the data folder
    counts them there."""
    shard: Annotated[HostOptions, tyro.conf.OmitArgPrefixes] = HostOptions()
    metrics: Annotated[MetricsOptions, tyro.conf.OmitArgPrefixes] = MetricsOptions()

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
        from study_server.serving.drain import unmark
        from study_server.web.workers import WORKER_ENV

        # `study-server drain` was for this restart (not a worker's: the entry restarts one
        # that died, which must not end a drain).
        if WORKER_ENV not in os.environ and unmark(self.data):
            print(f"{self.data} was draining: this start takes arrivals again", flush=True)
        from study_server.serving import monitor_all

        monitor_all.check(self)
        if self.workers != 1 or self.shard.host_id is not None:  # a host of several: its entry
            from study_server.web.workers import serve_workers

            if self.workers < 1:
                raise SystemExit(f"error: --workers must be >= 1, got {self.workers}")
            serve_workers(self)
            return
        from study_server.serving import metrics_endpoint

        # Before the app: a busy metrics port stops the start in one line, as a busy --port.
        endpoint = metrics_endpoint.start(self.metrics, "serve", self.data, protocol.name)
        store = ParticipantStore(self.data)
        for problem in store.problems():  # they are left out; everyone else is served
            print(f"warning: {problem}", flush=True)
        app = StudyApp(
            protocol, store, self.host, self.port, lock_sha256=lock.sha256 if lock else None,
            limits=self.limits, base_url=self.base_url, release_after_s=self.release_after_s,
            open_link_per_minute=self.open_link_per_minute, open_link_max=self.open_link_max,
            open_link_per_address=self.open_link_per_address,
        )  # fmt: skip
        # First thing once the app exists: a stop that comes during the rest of the start (a
        # service manager's, right after it) closes the sessions too.
        stop = StopSignal()
        # Its imports take a second or two: not at the first participant's first episode end.
        threading.Thread(target=app.bonus_pool.start, name="bonus-child", daemon=True).start()
        app.registry.freeze_gc_when_warm()
        # Participants an earlier run left unfinished: ended (abandoned, timed out) past the limits.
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
        if endpoint is not None:
            endpoint.add(metrics_endpoint.app_figures(app))
            print(endpoint.announce(), flush=True)
        monitor, feeds = None, []
        try:
            feeds = monitor_all.process_feeds(self, app.registry)
            if self.monitor_port is not None:
                from study_server.web.monitor import MonitorApp

                monitor = MonitorApp(
                    app.registry, self.monitor_host, self.monitor_port, limits=self.limits
                )
                print(f"Monitor, for the experimenter only: {monitor.url()}", flush=True)
            stop.wait()
        finally:
            try:
                app.stop()
            finally:
                if monitor is not None:
                    monitor.stop()
                for feed in feeds:
                    feed.stop()
                if endpoint is not None:
                    endpoint.stop()
