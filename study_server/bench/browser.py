"""Key-to-server latency through a real browser (headless Debian Chromium, driven by playwright).

The page stamps each key event with ``performance.timeOrigin + performance.now()`` (ms since the
epoch) and the server stamps its receipt in the key callback with ``time.time()``: same machine,
same clock, so the difference is the whole path (browser event -> keys.js -> viser websocket ->
server event loop). The participant is in a practice episode meanwhile, so the page renders the game
at 50 Hz as in the study. Also here: the steps this measurement's participant takes to a practice
episode (the tests have their own, in tests/helpers.py: the bench is not a test library); Chromium
itself is launched by ``clients/browser.py``.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from study_server.bench import Row
from study_server.clients.browser import chromium_missing, launch
from study_server.clients.browser_page import running_app, start_practice, wait_for
from study_server.paths import PROJECT
from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore

REPO = PROJECT
SMOKE = REPO / "protocols" / "smoke.toml"


def measure_latency(n: int, workdir: Path) -> dict[str, np.ndarray]:
    """Press and release ArrowLeft ``n`` times during a practice episode; latencies in ms."""
    from playwright.sync_api import sync_playwright

    protocol = load_protocol(SMOKE)
    data = workdir / "participants"
    _, token = ParticipantStore(data).create(protocol)
    with running_app(protocol, data) as app, sync_playwright() as pw:
        browser = launch(pw)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 720})
            client, session = start_practice(page, app, token)
            frames = "window.__viserTestpoints.rendererInfo.render.frame"
            f0, t0 = page.evaluate(frames), time.perf_counter()
            time.sleep(1.0)
            fps = (page.evaluate(frames) - f0) / (time.perf_counter() - t0)
            first = len(client.key_log)
            for _ in range(n):
                # Left alone keeps the lander mostly in view (Up would fly it off screen).
                page.keyboard.down("ArrowLeft")
                time.sleep(0.01)
                page.keyboard.up("ArrowLeft")
                time.sleep(0.01)
            wait_for(lambda: len(client.key_log) >= first + 2 * n, 10, "every key payload")
            log = np.array(list(client.key_log)[first : first + 2 * n])
            handler = log[:, 3] - log[:, 2]  # keys.js handler -> server
            event = log[:, 3] - log[:, 1]  # the key event itself -> server
            client.rtt_ms.clear()
            for _ in range(n // 4):
                client.bridge.ping()
                time.sleep(0.02)
            wait_for(lambda: len(client.rtt_ms) >= n // 4, 10, "every pong")
            rtt = np.array(client.rtt_ms)
        finally:
            browser.close()
    return {"latency": handler, "event": event, "rtt": rtt, "fps": np.array([fps])}


def measure(cfg) -> list[Row]:
    if cfg.extra.get("browser", "1") == "0":
        return []
    reason = chromium_missing()
    if reason is not None:
        return [Row("browser", "key -> server (real browser)", "ms", float("nan"), note=reason)]
    n = 20 if cfg.quick else 200
    workdir = Path(tempfile.mkdtemp(prefix="bench-browser-"))
    try:
        res = measure_latency(n, workdir)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    lat, event, rtt = res["latency"], res["event"], res["rtt"]
    rows = [
        Row(
            "browser",
            "key -> server (real browser)",
            "ms",
            float(np.median(lat)),
            float(np.percentile(lat, 99)),
            f"{len(lat)} key changes (down + up): keys.js handler to server callback; "
            "headless Chromium, software GL, loopback",
        ),
        Row(
            "browser",
            "key event -> server (incl. page busy)",
            "ms",
            float(np.median(event)),
            float(np.percentile(event, 99)),
            "from the DOM event's own timestamp: adds the wait for the page's main thread",
        ),
    ]
    rows.append(
        Row(
            "browser",
            "page frames rendered per second",
            "fps",
            float(res["fps"][0]),
            None,
            "WebGL frames the page drew in 1 s of play (the server sends 50 updates/s)",
        )
    )
    if len(rtt):
        rows.append(
            Row(
                "browser",
                "server -> page -> server round trip",
                "ms",
                float(np.median(rtt)),
                float(np.percentile(rtt, 99)),
                f"{len(rtt)} pings during play (RunJavascript -> pong)",
            )
        )
    return rows
