"""Bench section ``load``: N participants at once through the real server and protocol.

For each N (1, 4, 8, 12 by default) the section creates N participants on the ``server``
section's bench protocol (long blocks of 500-step episodes, the empowerment bonus on in both
conditions, a fine-tune after every episode), starts ``study-server serve`` as its own process
on that folder, and starts the N pages in one other process (``clients.ws_participant``: websocket
clients speaking viser's protocol as the page does, a scripted pilot pressing keys at 50 Hz, no
rendering), so the server's figures are the server's alone. Once every page plays a copilot
block it measures for ``seconds``, then stops the server with SIGTERM (as a service manager does).

Figures per N, all from the server's side:
- ``rate``: steps per second of play (breaks excluded), and the worst episode's;
- ``step interval``: between consecutive steps' recorded ``server_t`` (the time each step's
  frame left the game loop, in ``transitions/*.npz`` and the aborted journals), p99 and the share
  over 25 ms; ``late`` is the game loop's own count (steps later than one period after their
  deadline) summed over the episodes that ended in the window;
- ``server CPU`` (per cent of one core, over the window, every server process and child) and
  peak RSS; ``pages' CPU``, the pages' own process, which shares the machine's cores.

The last row is the most participants whose p99 interval stayed <= 25 ms (and at every smaller
N). Options, as ``--extra`` key value pairs: ``load_n 1,4,8`` (the Ns), ``load_seconds 30``,
``load_workers 2`` (``serve --workers``), ``load_protocol study`` (``VARIANTS``: the bench
protocol with one load taken away, to see what the p99 is made of), ``load_history 60`` (each
participant has already played that many full-length practice episodes, by a Laggy bot on an
accelerated clock before the server starts, as late in a study session: what grows with a
participant's recordings is then in the figures). The machine's other load
counts: the load average is in the CPU row's note.
"""

from __future__ import annotations

import http.client
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study_server.bench import Row
from study_server.bench.server import bench_protocol
from study_server.copilot.full_pilot import make_pilot
from study_server.event_log import Kind
from study_server.experimenter.bot import drive
from study_server.paths import FULL_PILOT
from study_server.server.game_loop import AcceleratedClock, PilotKeys
from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_events
from study_server.server.registry import SessionRegistry
from study_server.server.storage import ParticipantStore
from study_server.web.workers import STOP_S as WORKER_STOP_S

NS = (1, 4, 8, 12)
P99_GOAL_MS = 25.0
# ``load_protocol``: the bench protocol as it is, or with one load taken away, to see what the
# p99 is made of (each edits the bench protocol's text).
VARIANTS = {
    "bench": "the bonus in both conditions, 0.5 s breaks",
    "study": "the no-emp condition without the bonus and 1.5 s breaks, as the study's protocol",
    "no_finetune": "no fine-tunes",
    "no_bonus": "no bonus in either condition",
}


def protocol_variant_check(variant: str) -> None:
    if variant not in VARIANTS:
        raise SystemExit(f"load_protocol must be one of {', '.join(VARIANTS)}, got {variant!r}")


def protocol_variant(path: Path, variant: str) -> Path:
    """Edit the bench protocol at ``path`` into ``variant`` (``VARIANTS``); returns ``path``."""
    protocol_variant_check(variant)
    t = path.read_text()
    if variant == "study":
        i = t.index("[conditions.noemp]")
        t = t[:i] + t[i:].replace("c_emp = 0.001\n", "c_emp = 0.0\n", 1)
        t = t.replace("pause_s = 0.5", "pause_s = 1.5")
    elif variant == "no_finetune":
        t = t.replace("finetune = true", "finetune = false")
    elif variant == "no_bonus":
        t = t.replace("c_emp = 0.001\n", "c_emp = 0.0\n")
    path.write_text(t)
    return path


SERVER_START_S = 180.0  # a loaded machine imports torch and viser slowly
STOP_S = WORKER_STOP_S + 30.0  # SIGTERM, then this long before SIGKILL (workers stop first)


@dataclass
class LoadResult:
    n: int
    intervals: np.ndarray  # s, every participant's consecutive steps in the window
    episode_hz: list[float]  # per episode (or the part of it in the window)
    late: int
    cpu_percent: float
    pages_cpu_percent: float  # the websocket pages' process, on the same cores
    rss_mb: float
    load: float
    frames: int  # frames the pages received in play


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen, timeout: float) -> None:
    """Until the server answers a page request on ``port`` (``serve --workers`` listens on its
    entry port before its workers are up, and answers only once they are)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with {proc.returncode} before listening")
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5.0)
        try:
            conn.request("GET", "/")
            conn.getresponse().read()
            return
        except OSError:
            time.sleep(0.25)
        finally:
            conn.close()
    raise TimeoutError(f"the server did not answer on port {port} within {timeout:.0f} s")


def stop_process(proc: subprocess.Popen, timeout: float = STOP_S) -> int:
    """SIGTERM, then SIGKILL after ``timeout``; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    return proc.returncode


class ProcessSampler:
    """CPU seconds and peak RSS of a process and all its children (psutil), sampled on a thread."""

    def __init__(self, pid: int, every_s: float = 0.5):
        import psutil

        self._psutil = psutil
        self.root = psutil.Process(pid)
        self.peak_rss = 0
        self._cpu: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(every_s,), daemon=True)
        self._thread.start()

    def _tree(self) -> list:
        try:
            return [self.root, *self.root.children(recursive=True)]
        except self._psutil.Error:
            return []

    def cpu_seconds(self) -> float:
        for p in self._tree():
            try:
                t = p.cpu_times()
                self._cpu[p.pid] = t.user + t.system
            except self._psutil.Error:
                pass  # gone: its last sample stays counted
        return sum(self._cpu.values())

    def _run(self, every_s: float) -> None:
        while not self._stop.wait(every_s):
            rss = 0
            for p in self._tree():
                try:
                    rss += p.memory_info().rss
                except self._psutil.Error:
                    pass
            self.peak_rss = max(self.peak_rss, rss)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)


def step_times(pdir: Path) -> list[np.ndarray]:
    """Each recorded episode's (completed or aborted) per-step ``server_t``."""
    out = []
    for e in read_events(pdir):
        if e.get("type") == Kind.EPISODE_END and e.get("transitions"):
            with np.load(pdir / e["transitions"]) as z:
                out.append(np.asarray(z["server_t"], dtype=np.float64))
    for p in sorted((pdir / "rrd").glob("*.aborted.jsonl")):
        ts = [json.loads(line)["server_t"] for line in p.read_text().splitlines() if line.strip()]
        out.append(np.asarray(ts, dtype=np.float64))
    return out


def with_history(path: Path, episodes: int) -> Path:
    """The protocol at ``path`` with a practice block of ``episodes`` 500-step episodes."""
    t = re.sub(r"\[practice\][^\n]*\nepisodes = \d+\nmax_steps = \d+",
               f"[practice]\nepisodes = {episodes}\nmax_steps = 500", path.read_text())  # fmt: skip
    path.write_text(t)
    return path


def play_history(store: ParticipantStore, protocol, tokens: list[str], seed: int) -> None:
    """Each participant through consent and the whole practice block, by Laggy bots at once on
    an accelerated clock, stopped at the first copilot episode's break."""
    registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
    practice = protocol.practice.episodes
    try:
        threads = []
        for i, token in enumerate(tokens):
            keys = PilotKeys(make_pilot("laggy", str(FULL_PILOT), seed + i))
            session = registry.get(token, keys=keys)
            stop = threading.Event()
            session.add_listener(
                lambda kind, _p, s=session, stop=stop: (
                    kind == "view" and len(s.outcomes()) >= practice and stop.set()
                )
            )
            rng = np.random.default_rng(seed + i)
            threads.append(threading.Thread(target=drive, args=(session, rng, 1800.0, stop)))
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        registry.close_all()
    for token in tokens:
        rec = store.by_token(token)
        assert rec is not None
        done = sum(e.get("type") == Kind.EPISODE_END for e in read_events(store.dir(rec.id)))
        if done != practice:
            raise RuntimeError(f"{rec.id}: {done} history episodes, not {practice}")


def run_load(
    tmp: Path, n: int, seconds: float, workers: int, variant: str = "bench", history: int = 0
) -> LoadResult:
    protocol_path = protocol_variant(bench_protocol(tmp), variant)
    if history:
        with_history(protocol_path, history)
    protocol = load_protocol(protocol_path, allow_outside=True)
    data = tmp / f"participants_{n}"
    store = ParticipantStore(data)
    tokens = [store.create(protocol)[1] for _ in range(n)]
    if history:
        play_history(store, protocol, tokens, seed=n)
    port = free_port()
    serve = [sys.executable, "-m", "study_server.cli", "serve", "--protocol", str(protocol_path),
             "--data", str(data), "--port", str(port), "--allow-outside-paths"]  # fmt: skip
    if workers > 1:
        serve += ["--workers", str(workers)]
    log = open(tmp / f"server_{n}.log", "w")
    server = subprocess.Popen(serve, stdout=log, stderr=subprocess.STDOUT)
    sampler = None
    try:
        wait_for_port(port, server, SERVER_START_S)
        sampler = ProcessSampler(server.pid)
        client_cmd = [sys.executable, "-m", "study_server.clients.ws_participant",
                      "--url", f"http://127.0.0.1:{port}/", "--seconds", str(seconds),
                      "--timeout", str(SERVER_START_S)]  # fmt: skip
        for t in tokens:
            client_cmd.append(f"--token={t}")  # a token may begin with "-"
        client = subprocess.Popen(client_cmd, stdout=subprocess.PIPE, text=True)
        pages = ProcessSampler(client.pid)
        t_start = t_end = None
        cpu0 = pages0 = pages1 = 0.0
        counts: list[dict] = []
        assert client.stdout is not None
        for line in client.stdout:
            msg = json.loads(line)
            if "all_playing" in msg:
                t_start, cpu0 = float(msg["all_playing"]), sampler.cpu_seconds()
                pages0 = pages.cpu_seconds()
                sampler.peak_rss = 0  # the figure is the peak while everyone plays
            elif "end" in msg:
                t_end, counts = float(msg["end"]), msg["participants"]
                pages1 = pages.cpu_seconds()
        cpu1 = sampler.cpu_seconds()
        pages.close()
        if client.wait(30) != 0 or t_start is None or t_end is None:
            raise RuntimeError(f"the websocket clients failed (exit {client.returncode})")
        load = os.getloadavg()[0]
    finally:
        if sampler is not None:
            sampler.close()
        code = stop_process(server)
        log.close()
    if code not in (0, -signal.SIGTERM):
        raise RuntimeError(f"the server exited with {code} on SIGTERM (log: server_{n}.log)")
    intervals, episode_hz, late = [], [], 0
    for rec in store.list():
        pdir = data / rec.id
        for ts in step_times(pdir):
            ts = ts[(ts >= t_start) & (ts <= t_end)]
            if len(ts) > 25:  # half a second at least: a rate of its own
                d = np.diff(ts)
                intervals.append(d)
                episode_hz.append(len(d) / float(d.sum()))
        late += sum(
            int(e.get("late_steps", 0))
            for e in read_events(pdir)
            if e.get("type") == Kind.EPISODE_END and t_start <= float(e["t"]) <= t_end
        )
    return LoadResult(
        n=n,
        intervals=np.concatenate(intervals) if intervals else np.zeros(0),
        episode_hz=episode_hz,
        late=late,
        cpu_percent=100.0 * (cpu1 - cpu0) / (t_end - t_start),
        pages_cpu_percent=100.0 * (pages1 - pages0) / (t_end - t_start),
        rss_mb=sampler.peak_rss / 2**20 if sampler is not None else float("nan"),
        load=load,
        frames=sum(int(c["frames"]) for c in counts),
    )


def rows_for(r: LoadResult) -> list[Row]:
    who = f"{r.n} participant{'s' if r.n > 1 else ''}"
    ms = r.intervals * 1e3
    if len(ms) == 0:
        return [Row("load", f"rate, {who}", "Hz", float("nan"), None, "no steps in the window")]
    hz = len(ms) / float(r.intervals.sum())
    over = 100.0 * float((ms > P99_GOAL_MS).mean())
    return [
        Row("load", f"rate, {who}", "Hz", hz, None,
            f"worst episode {min(r.episode_hz):.1f} Hz; {len(ms)} intervals"),
        Row("load", f"step interval, {who}", "ms", float(np.median(ms)),
            float(np.percentile(ms, 99)),
            f"{over:.1f} % > 25 ms; late steps {r.late}; goal p99 <= 25 ms"),
        Row("load", f"server CPU, {who}", "% of a core", r.cpu_percent, None,
            f"load average {r.load:.1f} on {os.cpu_count()} cores"),
        Row("load", f"pages' CPU, {who}", "% of a core", r.pages_cpu_percent, None,
            "the websocket pages' own process, on the same cores"),
        Row("load", f"server RSS, {who}", "MB", r.rss_mb, None,
            f"peak while all play; {r.frames} frames reached the pages"),
    ]  # fmt: skip


def most_within_goal(results: list[LoadResult]) -> int:
    """The largest N whose p99 interval held <= 25 ms, every smaller N holding too (0: none)."""
    best = 0
    for r in sorted(results, key=lambda r: r.n):
        if len(r.intervals) == 0 or np.percentile(r.intervals * 1e3, 99) > P99_GOAL_MS:
            break
        best = r.n
    return best


def measure(cfg) -> list[Row]:
    ns = tuple(int(x) for x in cfg.extra.get("load_n", ",".join(map(str, NS))).split(","))
    seconds = float(cfg.extra.get("load_seconds", 10.0 if cfg.quick else 30.0))
    workers = int(cfg.extra.get("load_workers", 1))
    variant = cfg.extra.get("load_protocol", "bench")
    protocol_variant_check(variant)
    history = int(cfg.extra.get("load_history", 0))
    rows: list[Row] = []
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-load-") as d:
        for n in ns:
            r = run_load(Path(d), n, seconds, workers, variant, history)
            results.append(r)
            rows += rows_for(r)
    best = most_within_goal(results)
    note = f"of N = {', '.join(map(str, ns))}; serve --workers {workers}"
    if variant != "bench":
        note += f"; load_protocol {variant}: {VARIANTS[variant]}"
    if history:
        note += f"; load_history {history}: {history} practice episodes played before"
    rows.append(
        Row("load", "most participants with p99 <= 25 ms", "participants", best, None, note)
    )
    return rows
