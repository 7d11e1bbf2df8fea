"""The device and connection check of one page, before consent (``server/device.py`` has the
rules and the verdict; ``web_assets/device.js`` the page's side).

While the check page is shown the server pings the page ``device.PINGS`` times over
``device.MEASURE_S`` (the key bridge's ping: each pong gives a round trip), and the page, once a
key is pressed, counts its frames for ``MEASURE_S`` and reports them with its viewport and user
agent. With both in, ``device.evaluate`` decides and ``Session.device_checked`` records it and
moves on: to consent, or to the screened-out page. Runs on the client's worker thread, except
``pong`` (viser's event loop: one list append) and the pinger (its own short-lived thread, which
only posts to the worker).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

from study_server.paths import WEB_ASSETS
from study_server.server.device import MEASURE_S, PINGS, DeviceReport, evaluate
from study_server.web.keys import run_js

log = logging.getLogger(__name__)

DEVICE_JS = WEB_ASSETS / "device.js"
LATE_PONG_S = 0.5  # how long after the last ping its pong may still come
CHECK_TEXT = (
    "**Before we start: a quick check of your computer.**\n\n"
    "This study is played with the arrow keys of a keyboard, in a large enough browser window, "
    "over a steady connection. **Please press any key on your keyboard** (for example the space "
    "bar); the check then takes about three seconds. Please keep this window in front meanwhile."
)
MEASURING_TEXT = "_Checking... (about three seconds)_"


class DeviceCheck:
    """The check of one ClientApp's page (``client``: its ``post``, ``bridge``, ``session``)."""

    def __init__(self, client: Any):
        self.client = client
        self._run = 0
        self._rtt: list[float] = []
        self._report: DeviceReport | None = None
        self._pinged = False
        self._decided = False

    def start(self) -> None:
        """The check page is on screen: (re)start the measurement."""
        self._run += 1
        self._rtt, self._report, self._pinged, self._decided = [], None, False, False
        cfg = json.dumps({"measure_ms": MEASURE_S * 1e3})
        run_js(
            self.client.client,
            DEVICE_JS.read_text(encoding="utf-8") + f"\nwindow.__aveDevice.run({cfg});",
        )
        threading.Thread(
            target=self._pinger, args=(self._run,), name="device-check-pings", daemon=True
        ).start()

    def no_keyboard(self) -> None:
        """The participant says they have no keyboard: measure the rest without a key press."""
        run_js(self.client.client, "window.__aveDevice && window.__aveDevice.noKeyboard();")

    def pong(self, rtt_ms: float) -> None:
        self._rtt.append(rtt_ms)

    def report(self, report: DeviceReport) -> None:
        if self._report is None:
            self._report = report
            self._decide()

    def _pinger(self, run: int) -> None:
        for _ in range(PINGS):
            if run != self._run or self.client.closed:
                return
            self.client.post(self.client.bridge.ping)
            time.sleep(MEASURE_S / PINGS)
        time.sleep(LATE_PONG_S)
        self.client.post(lambda: self._pings_done(run))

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
        log.info(
            "%s: device check %s%s", session.participant_id,
            "passed" if result["passed"] else "failed: ", "; ".join(result["reasons"]),
        )  # fmt: skip
        session.device_checked(result)
