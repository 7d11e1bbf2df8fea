"""The break page's warning before the protocol's ``max_break_s`` ends the session as abandoned.

The session says how long the break may still last (``SessionView.break_left_s``, as of the
view); the page counts down itself, so no message a second is sent: a hidden line in the break
page, shown by a timer once ``warn_s(limit)`` seconds are left, then its minutes and seconds kept
current until the session ends (its page replaces this one)."""

from __future__ import annotations

import json

WARN_S = 120.0  # the warning shows this long before the limit ...
WARN_FRACTION = 0.5  # ... or this part of the whole limit, if that is shorter
ELEMENT_ID = "ave-break-warning"
HTML = (
    f'<div id="{ELEMENT_ID}" role="alert" style="display:none;margin:4px 12px;padding:8px 10px;'
    'border-radius:4px;background:#fff4e6;color:#d9480f;font-weight:600"></div>'
)


def warn_s(max_break_s: float) -> float:
    return min(WARN_S, WARN_FRACTION * max_break_s)


def countdown_js(left_s: float, max_break_s: float) -> str:
    """The page's timer: show the warning ``warn_s`` before the end, ``left_s`` from now."""
    cfg = json.dumps(
        {"id": ELEMENT_ID, "left_ms": left_s * 1e3, "warn_ms": warn_s(max_break_s) * 1e3}
    )
    return (
        "(function (cfg) {"
        " clearInterval(window.__aveBreakWarn);"
        " const end = performance.now() + cfg.left_ms;"
        " let seen = false;"  # the page's HTML may be drawn after this script runs
        " const tick = function () {"
        "  const el = document.getElementById(cfg.id);"
        "  if (!el) { if (seen) clearInterval(window.__aveBreakWarn); return; }"
        "  seen = true;"
        "  const left = Math.max(0, Math.round((end - performance.now()) / 1000));"
        "  if (left * 1000 > cfg.warn_ms) return;"
        "  const m = Math.floor(left / 60), s = left % 60;"
        "  const when = (m ? m + ' min ' : '') + s + ' s';"
        "  el.textContent = 'This break has lasted long: the session ends in ' + when +"
        "   ' unless you start the next episode (press Space).';"
        "  el.style.display = 'block';"
        " };"
        " window.__aveBreakWarn = setInterval(tick, 1000);"
        " tick();"
        f"}})({cfg});"
    )
