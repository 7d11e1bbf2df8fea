"""Bench section ``monitor``: what watching a participant live costs their game loop.

- ``step interval, 4 sessions, ...``: the server section's scripted participants
  (``server.run_sessions``: real Sessions on the real clock, recorder, copilots, bonus and
  fine-tunes) in three runs: alone; with the experimenter's monitor open in headless Chromium
  and watching nobody (the table only); and with it watching the first of them (``&w=<id>``),
  drawing that game from the same frames the participant's page gets. The watched run is
  reported for all four loops and for the watched one alone. The browser here shares the
  machine's cores with the loops (an experimenter watches from their own machine), so its
  rendering competes with them for CPU: the middle run shows how much of the difference that is.
- ``watcher listener, per frame``: the time the game loop's thread spends in the monitor's
  listener per frame (it only stores the frame; the drawing is the monitor's worker's), timed
  around each call during the watched run.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from study_server.bench import Row, summarize
from study_server.bench.browser import wait_for
from study_server.bench.server import run_sessions
from study_server.clients.browser import chromium_missing, launch
from study_server.server.registry import SessionRegistry

SESSIONS = 4


def _intervals(results: list, t_start: float) -> np.ndarray:
    parts = [np.diff(r.step_times[r.step_times >= t_start]) for r in results]
    return np.concatenate(parts) if parts else np.empty(0)


class Watcher:
    """The monitor and a browser on it (``start``), watching the first session or nobody; the
    time of every listener call on the loop's thread is kept in ``listener_s``."""

    def __init__(self, pw, watch: bool):
        self.pw = pw
        self.watch = watch
        self.monitor = None
        self.browser = None
        self.session = None
        self.client = None
        self.listener_s: list[float] = []

    def start(self, registry: SessionRegistry) -> None:
        from study_server.web.monitor import MonitorApp

        self.session = registry.live()[0]
        pid = self.session.participant_id
        self.monitor = MonitorApp(registry, port=0)
        self.browser = launch(self.pw)
        page = self.browser.new_page(viewport={"width": 1280, "height": 720})
        page.goto(self.monitor.url(watch=pid if self.watch else None))

        def ready():
            clients = list(self.monitor.clients.values())
            want = pid if self.watch else None
            return next((c for c in clients if c.authorized and c.watched == want), None)

        client = self.client = wait_for(ready, 60, "the monitor page")
        page.locator(f'#active tr[data-pid="{pid}"]').wait_for(timeout=30_000)
        if not self.watch:
            return
        timed, keep = client._listener, self.listener_s

        def listener(pid, kind, payload):  # the instrument, around the monitor's own listener
            t0 = time.perf_counter()
            timed(pid, kind, payload)
            if kind == "frame":
                keep.append(time.perf_counter() - t0)

        client._listener = listener  # looked up on every call by the session's subscription
        wait_for(lambda: client.renderer.frames_drawn > 50, 30, "the watch view to draw")

    def stop(self) -> None:
        if self.browser is not None:
            self.browser.close()
        if self.monitor is not None:
            self.monitor.stop()


def _row(name: str, intervals: np.ndarray, note: str) -> Row:
    late = int((intervals > 0.04).sum())
    return summarize("monitor", name, intervals, f"{late} intervals > 40 ms; {note}")


def measure(cfg) -> list[Row]:
    seconds = 6.0 if cfg.quick else 20.0
    who = f"{SESSIONS} sessions"
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench-monitor-") as d:
        results, t0 = run_sessions(Path(d) / "unwatched", SESSIONS, seconds, cfg.seed)
        load = os.getloadavg()[0]
        rows.append(_row(f"step interval, {who}, no monitor", _intervals(results, t0),
                         f"load average {load:.1f}"))  # fmt: skip
        reason = chromium_missing()
        if reason is not None:
            rows.append(Row("monitor", "step interval, watched", "ms", float("nan"), note=reason))
            return rows
        from playwright.sync_api import sync_playwright

        with sync_playwright() as pw:
            for watch in (False, True):
                watcher = Watcher(pw, watch)
                try:
                    results, t0 = run_sessions(
                        Path(d) / f"watch{int(watch)}", SESSIONS, seconds, cfg.seed,
                        on_start=watcher.start,
                    )  # fmt: skip
                    drawn = watcher.client.renderer.frames_drawn
                finally:
                    watcher.stop()
                load = os.getloadavg()[0]
                what = "one watched" if watch else "monitor open, watching nobody"
                rows.append(_row(f"step interval, {who}, {what}", _intervals(results, t0),
                                 f"monitor in headless Chromium on the same cores; "
                                 f"load average {load:.1f}"))  # fmt: skip
        own = _intervals(watcher.session.loop_stats, t0)
        rows.append(_row("step interval, the watched session", own,
                         f"{drawn} frames drawn on the monitor page"))  # fmt: skip
        us = np.asarray(watcher.listener_s) * 1e6
        rows.append(
            Row("monitor", "watcher listener, per frame (on the game loop)", "us",
                float(np.median(us)), float(np.percentile(us, 99)),
                f"{len(us)} calls: the listener only stores the frame")
        )  # fmt: skip
    return rows
