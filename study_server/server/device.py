"""The protocol's ``[device]`` table and the device and connection check before consent.

Before consent the page measures what the study needs of the participant's machine (the web
side: ``web/device_check.py`` and ``web_assets/device.js``): a physical keyboard (a key press is
asked for), the viewport, frames drawn per second over ``MEASURE_S``, the websocket round trip
(the server's pings) and the user agent. ``evaluate`` compares them with the protocol's
thresholds; the session records the result (a ``device_check`` event) and either goes on to
consent or ends as ``screened_out``, a terminal phase: such a participant never plays and is
not a participant of the analysis. Layout (every key optional; the defaults below)::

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

MEASURE_S = 3.0  # how long the page counts frames, and the server pings
PINGS = 20  # round trips measured, one every MEASURE_S / PINGS
MIN_PINGS = 5  # fewer answered pings: the round trip counts as not measured (a failure)
MAX_VIEWPORT_PX = 100_000


@dataclass(frozen=True)
class DeviceRules:
    """The ``[device]`` table: the least the study needs of a participant's device."""

    min_fps: float = 30.0
    """Frames per second the page must draw (counted over 3 s, the game's scene on screen)."""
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

    @property
    def fps(self) -> float:
        return 1e3 * self.frames / self.span_ms if self.span_ms > 0 else 0.0


def evaluate(rules: DeviceRules, report: DeviceReport, rtt_ms: list[float]) -> dict:
    """The ``device_check`` event's fields: the measurements, ``passed`` and the ``reasons``
    (one short line per threshold missed; empty when passed)."""
    rtt = np.asarray([r for r in rtt_ms if math.isfinite(r) and r >= 0], dtype=float)
    median = float(np.median(rtt)) if len(rtt) else None
    p95 = float(np.percentile(rtt, 95)) if len(rtt) else None
    reasons = []
    if rules.require_keyboard and not report.keyboard:
        reasons.append("no physical keyboard (no key press)")
    if report.fps < rules.min_fps:
        reasons.append(f"{report.fps:.1f} frames/s, under {rules.min_fps:g}")
    w, h = rules.min_viewport
    if report.width < w or report.height < h:
        reasons.append(f"viewport {report.width}x{report.height}, smaller than {w}x{h}")
    if len(rtt) < MIN_PINGS:
        reasons.append(f"round trip not measured ({len(rtt)} of {PINGS} pings answered)")
    elif p95 is not None and p95 > rules.max_rtt_p95_ms:
        reasons.append(f"round trip p95 {p95:.0f} ms, over {rules.max_rtt_p95_ms:g} ms")
    return {
        "passed": not reasons,
        "reasons": reasons,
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
