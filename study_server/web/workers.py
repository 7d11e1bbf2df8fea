"""`serve --workers N`: the study served by N server processes that share one data folder.

One Python process runs every session's game loop, key bridge and scene pushes under one GIL,
and the between-episode jobs (settling the empowerment bonuses, fine-tuning) of the others compete
with them for it: ``study-server bench --sections load`` measures where that stops holding 50 Hz.
With ``--workers N`` this process serves no participant itself. It starts N ordinary ``serve``
processes (the same options, each on a port of its own, the next free one after ``--port``) and
answers at ``--port`` with a redirect: a link ``/?p=<token>`` goes to the worker that participant
was given the first time they came (the one with the fewest participants then), so a reload or a
second tab lands on the same worker, where the participant's session lives. A link without a
known token goes to the worker with the fewest participants, whose page asks for the access code;
a participant who types it there while their session lives on another worker is told it cannot
be opened now (``participant_folder.SessionLock``: one live session per participant, across
processes).

Stopping: SIGTERM or SIGINT (Ctrl-C) is passed to every worker, which closes its sessions as a
single ``serve`` does; a worker still running ``STOP_S`` later is killed. Every worker also gets
SIGTERM from the kernel if this process dies without stopping them (``PR_SET_PDEATHSIG``). A
worker that exits on its own is restarted on its port and the others go on
(``serving/restarts.py``: its participants' pages reconnect and resume); one that keeps dying
stops the others and this process with an error (a service manager then restarts the whole;
every session resumes from its folder).

Behind nginx (``--base-url``, the public address) the entry sends each page to its worker's
path on that address, ``/s/a<n>/`` (``serving/routes.py``), which nginx routes to the worker's
fixed port on this machine (``study-server deploy-nginx --workers N`` writes the routes): no
worker port is exposed, and the entry prints the study's one link and open link. Without
``--base-url`` (this machine only) the redirect names the worker's own port.
"""

from __future__ import annotations

import ctypes
import dataclasses
import http.server
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.parse
from pathlib import Path
from typing import Any

from study_server.server.protocol import load_protocol
from study_server.server.serve_address import record as record_serve_address
from study_server.server.storage import ParticipantStore
from study_server.serving import metrics_endpoint
from study_server.serving.entry import (
    HostAnswers,
    busy_ports,
    entry_links,
    host_answers,
    mark_shard,
)
from study_server.serving.host import ENTRY_ONLY, LOAD_PATH, WHERE_PATH
from study_server.serving.monitor_all import ENTRY_MONITOR, EntryMonitor, feed_key_for_workers
from study_server.serving.restarts import restart_or_give_up
from study_server.serving.routes import DEFAULT_HOST_ID, process_url
from study_server.web.monitor_feed import FEED_LINE
from study_server.web.stop_signal import StopSignal

log = logging.getLogger(__name__)

WORKER_ENV = "STUDY_SERVER_WORKER"  # set in a worker's environment: it is one, not a start
STOP_S = 20.0  # a worker still running this long after SIGTERM is killed
START_S = 180.0  # longest a worker may take to listen (imports torch and viser)
_OPEN = re.compile(r"Open (https?://[^\s/]+?)(?::(\d+))?/")
_PR_SET_PDEATHSIG = 1


try:  # looked up here, in the parent: between fork and exec the child only calls it
    _PRCTL: Any = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):  # not Linux: the parent's own SIGTERM handling still applies
    _PRCTL = None


def _die_with_parent() -> None:  # runs in the child between fork and exec
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, signal.SIGTERM)


def child_args(cfg: Any, port: int) -> list[str]:
    """``serve`` options of one worker: ``cfg``'s own, one worker, its port (and a base URL
    naming that port: the worker's pages are served from it, so their Origin is its own)."""
    out = ["serve"]
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):  # its flags carry no prefix (OmitArgPrefixes)
            values.update({g.name: getattr(value, g.name) for g in dataclasses.fields(value)})
        else:
            values[f.name] = value
    values.pop("workers")
    # The entry's own (serving/host.py, serving/monitor_all.py): a worker is one process.
    for name in (*ENTRY_ONLY, *ENTRY_MONITOR):
        values.pop(name)
    values["port"] = port
    if values.get("metrics_port") is not None:  # each its own, at its --port's offset
        values["metrics_port"] += port - cfg.port
    # --base-url stays the public address: behind the front each worker is a path on it
    # (serving/routes.py), so its pages' origin is the front's.
    for name, value in values.items():
        flag = "--" + name.replace("_", "-")
        if value is None:
            continue
        if isinstance(value, bool):
            out.append(flag if value else "--no-" + name.replace("_", "-"))
        elif isinstance(value, str | int | float | Path):
            out += [flag, str(value)]
        elif isinstance(value, tuple):  # tyro's nargs: the flag once, then every value
            if value:
                out += [flag, *map(str, value)]
        else:
            raise TypeError(f"serve --workers cannot pass --{name} ({type(value).__name__})")
    return out


def _netloc(hostname: str, port: int) -> str:
    """``host:port``; an IPv6 address goes back into the brackets that urllib's ``hostname``
    takes off (``[::1]:8081``, not ``::1:8081``, which no browser can open)."""
    return f"[{hostname}]:{port}" if ":" in hostname else f"{hostname}:{port}"


def _request_host(header: str | None, default: str) -> str:
    """The host name of a ``Host`` header (``name``, ``name:port``, ``[v6]`` or ``[v6]:port``)."""
    if not header:
        return default
    try:
        return urllib.parse.urlsplit("//" + header).hostname or default
    except ValueError:  # a malformed header (an unclosed bracket): the server's own name
        return default


class Worker:
    """One ``serve`` child: its process, the port it listens on, its participants."""

    def __init__(
        self, index: int, argv: list[str], port: int | None = None, env: dict | None = None
    ):
        self.index = index
        self.argv = argv
        self.env = env or {}  # more of its environment (its monitor feed's key)
        self.feed: str | None = None  # its monitor feed's address, from its output
        # Behind the front the port is fixed (nginx routes to it); else read from its output.
        self.port: int | None = port
        self.listening = threading.Event()
        self.participants: set[str] = set()
        self.restarts: list[float] = []  # when it was restarted (serving/restarts.py)
        self._spawn()

    def _spawn(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "study_server.cli", *self.argv],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
            # Its own process group: a Ctrl-C in the terminal reaches only this process, which
            # passes one SIGTERM on (a second signal would cut the worker's own stop short).
            start_new_session=True, preexec_fn=_die_with_parent,
            env={**os.environ, **self.env, WORKER_ENV: str(self.index)},
        )  # fmt: skip
        self._thread = threading.Thread(
            target=self._relay, name=f"worker-{self.index}", daemon=True
        )
        self._thread.start()

    def restart(self) -> None:
        """The same worker again (its index, port and participants), in a new process: its
        participants' pages reconnect by themselves and resume where they were."""
        self.restarts.append(time.monotonic())
        if self.port is not None and "--port" in self.argv:  # the port it had, for its pages
            self.argv[self.argv.index("--port") + 1] = str(self.port)
        self._spawn()

    def _relay(self) -> None:
        """The worker's output, line by line, prefixed; the port from its "Open ..." line."""
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            match = _OPEN.search(line)
            if match and not self.listening.is_set():
                if self.port is None:
                    self.port = int(match.group(2))
                self.listening.set()
            if line.startswith("Open "):  # the entry prints the study's links, once
                continue
            if line.startswith(FEED_LINE):  # loopback, no key: for the entry's monitor
                self.feed = line[len(FEED_LINE) :].strip()
                continue
            sys.stdout.write(f"[worker {self.index}] {line}")
            sys.stdout.flush()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)


def stop_all(workers: list[Worker], timeout: float = STOP_S) -> None:
    """SIGTERM to every worker, then SIGKILL to any still running ``timeout`` later."""
    for w in workers:
        w.stop()
    deadline = time.monotonic() + timeout
    for w in workers:
        try:
            w.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.error("worker %d did not stop within %.0f s: killed", w.index, timeout)
            w.proc.kill()
            w.proc.wait(10)


class Router:
    """Which worker serves which participant (sticky, the least loaded for a newcomer)."""

    def __init__(self, store: ParticipantStore, workers: list[Worker]):
        self.store, self.workers = store, workers
        self._owner: dict[str, Worker] = {}
        self._lock = threading.Lock()

    def worker_for(self, token: str) -> Worker:
        record = self.store.by_token(token) if token else None
        with self._lock:
            if record is not None and record.id in self._owner:
                return self._owner[record.id]
            worker = min(self.workers, key=lambda w: (len(w.participants), w.index))
            if record is not None:
                self._owner[record.id] = worker
                worker.participants.add(record.id)
            return worker


def worker_location(host: str, port: int, query: str) -> str:
    """Where the entry sends a page without ``--base-url`` (this machine only): its worker's
    port on the host the browser asked for, over plain http."""
    return f"http://{_netloc(host, port)}/" + (f"?{query}" if query else "")


def _handler(
    router: Router,
    default_host: str,
    base_url: str | None = None,
    answers: HostAnswers | None = None,
) -> type[http.server.BaseHTTPRequestHandler]:
    host_id = answers.load.host_id if answers is not None else DEFAULT_HOST_ID

    class Redirect(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            url = urllib.parse.urlsplit(self.path)
            if answers is not None and url.path in (LOAD_PATH, WHERE_PATH):  # the front asks
                status, body = answers.answer(url.path, url.query)
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
                return
            if url.path != "/":
                self.send_error(404)
                return
            token = urllib.parse.parse_qs(url.query).get("p", [""])[0][:200]
            worker = router.worker_for(token.strip())
            if answers is not None:
                answers.load.arriving(url.query, answers.id_param)
            if base_url:  # behind the front (nginx): the worker's path prefix on it
                where = process_url(base_url, host_id, worker.index, url.query)
            else:
                host = _request_host(self.headers.get("Host"), default_host)
                where = worker_location(host, worker.port, url.query)
            self.send_response(302)
            self.send_header("Location", where)
            self.send_header("Cache-Control", "no-store")
            self.end_headers()

        def log_message(self, format: str, *args: Any) -> None:
            pass  # the token is in the URL: never logged

    return Redirect


def serve_workers(cfg: Any) -> None:
    """Run ``cfg`` (a ``ServeConfig``) as ``cfg.workers`` processes behind a redirecting entry."""
    workers: list[Worker] = []
    # Not stopped at once by a second Ctrl-C: the workers' death signal would then cut their own
    # stops short.
    stop = StopSignal(second_stops_at_once=False)
    # The entry's port first: a busy one fails before any worker starts.
    httpd = http.server.ThreadingHTTPServer(
        (cfg.host, cfg.port), http.server.BaseHTTPRequestHandler
    )
    serving = False
    monitor: EntryMonitor | None = None
    mark_shard(cfg)  # a host of several: its data folder is its shard (serving/shard.py)
    study = load_protocol(cfg.protocol, allow_outside=cfg.allow_outside_paths).name
    endpoint = metrics_endpoint.start(cfg.metrics, "entry", cfg.data, study)
    try:
        # Started together (each imports torch and viser for seconds). Behind the front each
        # port is named in nginx's configuration (`deploy-nginx`): a busy one is an error;
        # else a worker whose port is busy takes the next free one and says which.
        ports = [cfg.port + 1 + i for i in range(cfg.workers)]
        if cfg.base_url:
            busy_ports(cfg.host, ports)
        env = feed_key_for_workers(cfg)  # with a monitor: each worker's feed key
        workers += [
            Worker(i, child_args(cfg, p), p if cfg.base_url else None, env)
            for i, p in enumerate(ports)
        ]
        deadline = time.monotonic() + START_S
        for w in workers:
            while not w.listening.wait(0.2):
                if stop.requested:
                    return
                if w.proc.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit(
                        f"error: serve worker {w.index} did not start (see its output)"
                    )
        store = ParticipantStore(cfg.data)
        answers = host_answers(cfg, store)
        router = Router(store, workers)
        httpd.RequestHandlerClass = _handler(router, cfg.host, cfg.base_url, answers)
        if endpoint is not None:
            load = answers.load if answers is not None else None
            endpoint.add(metrics_endpoint.entry_figures(workers, load))
        monitor = EntryMonitor(cfg, workers, store, env)
        threading.Thread(target=httpd.serve_forever, name="entry", daemon=True).start()
        serving = True
        # After the workers' own records: participant new's links name the entry, not a worker.
        record_serve_address(cfg.data, cfg.base_url or f"http://{_netloc(cfg.host, cfg.port)}/")
        listed = ", ".join(str(w.port) for w in workers)
        pids = ", ".join(str(w.proc.pid) for w in workers)
        print(
            f"study-server: {cfg.workers} workers on ports {listed} (pids {pids}).\n"
            + entry_links(cfg)
            + (endpoint.announce() + " (the workers' after it)\n" if endpoint else "")
            + monitor.announce()
            + "Each participant is sent on to one worker. Ctrl-C stops.",
            flush=True,
        )
        while not stop.requested:
            time.sleep(StopSignal.POLL_S)
            for w in workers:  # a dead worker is restarted; the others never notice
                if w.proc.poll() is not None:
                    restart_or_give_up(w)
    finally:
        if monitor is not None:
            monitor.stop()
        if serving:
            httpd.shutdown()
        httpd.server_close()
        stop_all(workers)
        if endpoint is not None:
            endpoint.stop()
