"""The protocol's ``[device]`` table and the device and connection check before consent.

Before consent the page measures what the study needs of the participant's machine (the web
side: ``web/device_check.py`` and ``web_assets/device.js``): a physical keyboard (a key press is
asked for), the viewport, the websocket round trip (the server's pings) and the user agent,
then the frames drawn per second over ``MEASURE_S`` while a lander flies over the game's scene
as in play. All of it after the key press: a page still loading answered pings up to a second
late, and a still page draws frames at twice play's rate.
``evaluate`` compares them with the protocol's thresholds and names what fell short
(``failed``); ``verdict`` says whether that is final. Only what cannot change ends the session
as ``screened_out`` (a terminal phase: such a participant never plays and is not a participant
of the analysis): no keyboard, or too slow a machine or connection on ``SLOW_TRIES`` checks. A
window too small is asked to be enlarged and checked again, as is a first slow check. Every
check is recorded (a ``device_check`` event, ``final`` saying which one decided). Layout (every
key optional; the defaults below)::

    [device]
    min_fps = 30.0                     # frames per second drawn over 3 s
    max_rtt_p95_ms = 150.0             # 95th percentile of the round trips measured
    min_viewport = [1024, 640]         # the page's inner width and height (CSS pixels)
    require_keyboard = true            # a physical key press is needed to go on

Without the table there is no check (participants start at consent).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

# After the key press (the page has loaded and settled): SETTLE_S, then PINGS round trips over
# PING_SPAN_S on the still page (the connection), then the game's scene moves and, LEAD_S later,
# the page counts its frames for MEASURE_S (the machine drawing what play draws).
SETTLE_S = 0.5
PINGS = 40
PING_SPAN_S = 2.0
LEAD_S = 0.3
MEASURE_S = 3.0
COUNT_AFTER_S = SETTLE_S + PING_SPAN_S + LEAD_S  # from the key press to the page's counting
SLOW_TRIES = 2  # too few frames or too slow round trips on this many checks: screened out
# What ``failed`` names; a check that failed on CHANGEABLE alone can be taken again at once.
FAILED_KINDS = ("keyboard", "fps", "viewport", "rtt")
CHANGEABLE = ("viewport",)
SLOW = ("fps", "rtt")
MIN_PINGS = 5  # fewer answered pings: the round trip counts as not measured (a failure)
MAX_VIEWPORT_PX = 100_000


@dataclass(frozen=True)
class DeviceRules:
    """The ``[device]`` table: the least the study needs of a participant's device."""

    min_fps: float = 30.0
    """Frames per second the page must draw (counted over 3 s while the game's scene moves)."""
    max_rtt_p95_ms: float = 150.0
    """The 95th percentile of the server -> page -> server round trips (ms) must be at most
    this."""
    min_viewport: tuple[int, int] = (1024, 640)
    """The page's inner width and height (CSS pixels) must be at least these."""
    require_keyboard: bool = True
    """A physical key press is asked for; a participant who says they have no keyboard (or
    whose page sends a key press no person made) is screened out."""


def parse_device(t: Any) -> DeviceRules:
    """The ``[device]`` table read from ``t`` (protocol._Table)."""
    d = DeviceRules()
    viewport = t.get("min_viewport", list, default=list(d.min_viewport))
    if len(viewport) != 2 or not all(
        isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= MAX_VIEWPORT_PX
        for v in viewport
    ):
        raise t.fail(
            "min_viewport", f"must be [width, height] in whole pixels (0 to {MAX_VIEWPORT_PX}), "
            f"got {viewport!r}"
        )  # fmt: skip
    rules = DeviceRules(
        min_fps=t.number("min_fps", 0.0, 1000.0, default=d.min_fps),
        max_rtt_p95_ms=t.number("max_rtt_p95_ms", 1.0, 60_000.0, default=d.max_rtt_p95_ms),
        min_viewport=(viewport[0], viewport[1]),
        require_keyboard=t.get("require_keyboard", bool, default=d.require_keyboard),
    )
    t.done()
    return rules


@dataclass(frozen=True)
class DeviceReport:
    """What the page measured (``web/page_reports.parse_device_report`` checked it)."""

    keyboard: bool  # a trusted key press arrived (False: "I have no keyboard")
    key: str  # its KeyboardEvent.code ("" without one)
    frames: int  # animation frames drawn in span_ms
    span_ms: float
    width: int  # window.innerWidth, innerHeight
    height: int
    ua: str  # navigator.userAgent (capped)
    touch_points: int  # navigator.maxTouchPoints
    coarse_pointer: bool  # matchMedia("(pointer: coarse)"): a finger rather than a mouse
    # "start": the key was pressed (or "I have no keyboard" confirmed), counting begins
    # COUNT_AFTER_S later (frames and span_ms are 0); "done": the frames counted over MEASURE_S.
    stage: str = "done"

    @property
    def fps(self) -> float:
        return 1e3 * self.frames / self.span_ms if self.span_ms > 0 else 0.0


def evaluate(rules: DeviceRules, report: DeviceReport, rtt_ms: list[float]) -> dict:
    """The ``device_check`` event's fields: the measurements, ``passed``, the ``reasons`` (one
    short line per threshold missed; empty when passed) and ``failed`` (their kinds, from
    ``FAILED_KINDS``, in the same order)."""
    rtt = np.asarray([r for r in rtt_ms if math.isfinite(r) and r >= 0], dtype=float)
    median = float(np.median(rtt)) if len(rtt) else None
    p95 = float(np.percentile(rtt, 95)) if len(rtt) else None
    reasons, failed = [], []
    if rules.require_keyboard and not report.keyboard:
        failed.append("keyboard")
        reasons.append("no physical keyboard (no key press)")
    if report.fps < rules.min_fps:
        failed.append("fps")
        reasons.append(f"{report.fps:.1f} frames/s, under {rules.min_fps:g}")
    w, h = rules.min_viewport
    if report.width < w or report.height < h:
        failed.append("viewport")
        reasons.append(f"viewport {report.width}x{report.height}, smaller than {w}x{h}")
    if len(rtt) < MIN_PINGS:
        failed.append("rtt")
        reasons.append(f"round trip not measured ({len(rtt)} of {PINGS} pings answered)")
    elif p95 is not None and p95 > rules.max_rtt_p95_ms:
        failed.append("rtt")
        reasons.append(f"round trip p95 {p95:.0f} ms, over {rules.max_rtt_p95_ms:g} ms")
    return {
        "passed": not reasons,
        "reasons": reasons,
        "failed": failed,
        "keyboard": report.keyboard,
        "key": report.key,
        "fps": round(report.fps, 2),
        "frames": report.frames,
        "span_ms": round(report.span_ms, 1),
        "viewport": [report.width, report.height],
        "rtt_median_ms": None if median is None else round(median, 2),
        "rtt_p95_ms": None if p95 is None else round(p95, 2),
        "pings": len(rtt),
        "ua": report.ua,
        "touch_points": report.touch_points,
        "coarse_pointer": report.coarse_pointer,
        "rules": {
            "min_fps": rules.min_fps,
            "max_rtt_p95_ms": rules.max_rtt_p95_ms,
            "min_viewport": list(rules.min_viewport),
            "require_keyboard": rules.require_keyboard,
        },
    }


def verdict(failed: list[str], slow_checks: int) -> bool:
    """Whether a check that ``failed`` on these kinds ends the session (screened out): no
    keyboard at once, too slow once ``slow_checks`` (this check included) reach ``SLOW_TRIES``;
    a window too small never (the participant can enlarge it and check again)."""
    if "keyboard" in failed:
        return True
    return any(kind in SLOW for kind in failed) and slow_checks >= SLOW_TRIES
