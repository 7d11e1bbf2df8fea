"""What the page reports beyond keys, checked (the page is not trusted): its URL parameters (in
the hello) and the device check's measurements. Every string is length-capped, every number
finite; anything else is dropped."""

from __future__ import annotations

import math
import re

from study_server.server.device import MAX_VIEWPORT_PX, DeviceReport

MAX_PARAMS = 16  # URL parameters read from a hello; the rest are ignored
MAX_PARAM_NAME = 40
MAX_PARAM_VALUE = 128
MAX_UA = 300
NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
KEY_CODE_RE = re.compile(r"[A-Za-z0-9]{0,32}")
REPORT_STAGES = ("start", "done")  # DeviceReport.stage


def parse_query(raw: object) -> dict[str, str | None]:
    """The page's URL parameters (``q`` of its hello): name -> value, names plain words. A value
    that is not a string of at most MAX_PARAM_VALUE characters (over-long, or null: keys.js
    sends a parameter given twice so) is None, never cut (a cut ID would be someone else's):
    the open link refuses a parameter of its own that is None (``open_link.OpenLink``)."""
    if not isinstance(raw, dict):
        return {}
    out: dict[str, str | None] = {}
    for name, value in list(raw.items())[:MAX_PARAMS]:
        if isinstance(name, str) and len(name) <= MAX_PARAM_NAME and NAME_RE.fullmatch(name):
            ok = isinstance(value, str) and len(value) <= MAX_PARAM_VALUE
            out[name] = value if ok else None
    return out


def parse_device_report(data: dict) -> DeviceReport | None:
    """The ``device`` payload's measurements, or None when any is malformed."""
    frames, span = data.get("frames"), data.get("ms")
    width, height = data.get("width"), data.get("height")
    touch, key = data.get("touch", 0), data.get("key", "")
    stage = data.get("stage", "done")
    if not (
        stage in REPORT_STAGES
        and _int(frames, 0, 10**6)
        and _int(width, 0, MAX_VIEWPORT_PX)
        and _int(height, 0, MAX_VIEWPORT_PX)
        and _int(touch, 0, 1000)
        and isinstance(span, int | float)
        and not isinstance(span, bool)
        and math.isfinite(span)
        and 0 <= span <= 3.6e6
        and isinstance(data.get("keyboard"), bool)
        and isinstance(data.get("coarse", False), bool)
        and isinstance(key, str)
        and KEY_CODE_RE.fullmatch(key)
    ):
        return None
    ua = data.get("ua", "")
    return DeviceReport(
        keyboard=data["keyboard"],
        key=key,
        frames=frames,
        span_ms=float(span),
        width=width,
        height=height,
        ua=ua[:MAX_UA] if isinstance(ua, str) else "",
        touch_points=touch,
        coarse_pointer=data.get("coarse", False),
        stage=stage,
    )


def _int(x: object, lo: int, hi: int) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and lo <= x <= hi
