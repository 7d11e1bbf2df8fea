"""The device check of one page, before consent (``server/device.py`` has the rules and the
verdict; ``web_assets/device.js`` the page's side; ``web/device_pages.py`` its pages).

The check measures what play needs, once the page has settled: nothing runs until the
participant presses a key (a page still loading answered pings up to a second late, and a still
page drew frames at twice play's rate). The key press starts it: after ``device.SETTLE_S`` the
server pings the still page ``device.PINGS`` times over ``device.PING_SPAN_S`` (the connection),
then flies a lander over a terrain at the game's 50 Hz (scene messages as an episode sends them)
while the page counts the frames it draws over ``device.MEASURE_S`` (the machine). With both in,
``device.evaluate`` decides: a pass goes on to consent; what can change (a window too small, a
first slow check) is recorded and asked again; only ``device.verdict``'s final failures end in
the screened-out page.
Runs on the client's worker thread, except ``pong`` (viser's event loop: one list append) and the
rehearsal (its own short-lived thread, which only posts to the worker).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

from study_server.lander.env import PAD_Y, AveLunarLander
from study_server.paths import WEB_ASSETS
from study_server.server.device import (
    COUNT_AFTER_S,
    LEAD_S,
    MEASURE_S,
    PING_SPAN_S,
    PINGS,
    SETTLE_S,
    SLOW,
    DeviceReport,
    evaluate,
    verdict,
)
from study_server.server.game_loop import HZ, make_frame
from study_server.web.device_pages import retry_text
from study_server.web.keys import run_js

log = logging.getLogger(__name__)

DEVICE_JS = WEB_ASSETS / "device.js"
LATE_PONG_S = 0.5  # the scene moves this much past the page's count (its report's way back)
REHEARSAL_KEY = "device-check"  # the terrain's key (an episode's replaces it)
REHEARSAL_SEED = 7  # a pad right of centre, so the lander crosses the scene


def rehearsal_action(obs: Any, step: int) -> int:
    """A lander that brakes its fall and sways from side to side, both engines' flames on and
    off (``env`` actions: 3 * main + side, side 0 = push left, 2 = push right)."""
    main = 1 if obs[3] < -0.15 else 0
    side = (0, 1, 2, 1)[(step // 25) % 4]
    return 3 * main + side


class DeviceCheck:
    """The check of one ClientApp's page (``client``: its ``post``, ``bridge``, ``renderer``,
    ``pages`` and ``session``)."""

    def __init__(self, client: Any):
        self.client = client
        self._run = 0
        self._rtt: list[float] = []
        self._report: DeviceReport | None = None
        self._started = self._pinged = self._decided = False
        self._checks = 0  # checks decided on this page
        self._slow_checks = 0  # ... that found it too slow (frames or round trips)

    def start(self) -> None:
        """The check page is on screen: (re)start, waiting for the key press."""
        self._run += 1
        self._rtt, self._report = [], None
        self._started = self._pinged = self._decided = False
        cfg = json.dumps({"measure_ms": MEASURE_S * 1e3, "settle_ms": COUNT_AFTER_S * 1e3})
        run_js(
            self.client.client,
            DEVICE_JS.read_text(encoding="utf-8") + f"\nwindow.__aveDevice.run({cfg});",
        )

    def no_keyboard(self) -> None:
        """The participant confirmed they have no keyboard: measure the rest without a key."""
        run_js(self.client.client, "window.__aveDevice && window.__aveDevice.noKeyboard();")

    def pong(self, rtt_ms: float) -> None:
        if self._started:
            self._rtt.append(rtt_ms)

    def report(self, report: DeviceReport) -> None:
        if report.stage == "start":
            if not self._started and not self._decided:
                self._started = True
                self.client.pages.device.measuring()
                threading.Thread(
                    target=self._rehearse, args=(self._run,), name="device-check", daemon=True
                ).start()
        elif self._started and self._report is None:
            self._report = report
            self._decide()

    def _live(self, run: int) -> bool:
        return run == self._run and not self.client.closed and not self._decided

    def _rehearse(self, run: int) -> None:
        """The pings on the still page, then play's frames (50 a second) while the page counts
        its own."""
        t0 = time.monotonic()
        for i in range(PINGS):
            time.sleep(max(0.0, t0 + SETTLE_S + i * PING_SPAN_S / PINGS - time.monotonic()))
            if not self._live(run):
                return
            self.client.post(self.client.bridge.ping)
        env = AveLunarLander(max_steps=10_000)
        obs, _ = env.reset(seed=REHEARSAL_SEED)
        polyline = [(float(x), float(y)) for x, y in env.terrain]
        flags = (float(env.helipad_x1), float(env.helipad_x2))
        renderer = self.client.renderer
        self.client.post(lambda: renderer.set_terrain(polyline, flags, PAD_Y, key=REHEARSAL_KEY))
        t1 = t0 + SETTLE_S + PING_SPAN_S
        for step in range(int((LEAD_S + MEASURE_S + LATE_PONG_S) * HZ)):
            time.sleep(max(0.0, t1 + step / HZ - time.monotonic()))
            if not self._live(run):
                return
            action = rehearsal_action(obs, step)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                obs, _ = env.reset(seed=REHEARSAL_SEED)
            f = make_frame(env, REHEARSAL_KEY, step, action, 0)
            self.client.post(lambda f=f: self._draw(run, f))
        self.client.post(lambda: self._draw(run, None))
        self.client.post(lambda: self._pings_done(run))

    def _draw(self, run: int, frame: Any) -> None:
        renderer = self.client.renderer
        if frame is None or run != self._run or self.client.pages.page != "device_check":
            renderer.set_bodies_visible(False)
            renderer.flames_off()
            return
        renderer.draw(frame.lander, frame.legs, frame.main_on, frame.side)

    def _pings_done(self, run: int) -> None:
        if run == self._run:
            self._pinged = True
            self._decide()

    def _decide(self) -> None:
        session = self.client.session
        if self._decided or self._report is None or not self._pinged or session is None:
            return
        rules = session.protocol.device
        if rules is None:
            return
        self._decided = True
        result = evaluate(rules, self._report, list(self._rtt))
        self._checks += 1
        if any(kind in SLOW for kind in result["failed"]):
            self._slow_checks += 1
        final = result["passed"] or verdict(result["failed"], self._slow_checks)
        result.update(check=self._checks, final=final)
        log.info(
            "%s: device check %d %s%s", session.participant_id, self._checks,
            "passed" if result["passed"] else "failed" + ("" if final else ", asked again") + ": ",
            "; ".join(result["reasons"]),
        )  # fmt: skip
        if final:
            self.client.pages.device.verdict = result
            session.device_checked(result)
            return
        # Recorded, and asked again: the session stays at the device check.
        session.recorder.event("device_check", **result)
        self.client.pages.device.check(retry_text(result, self._slow_checks))
