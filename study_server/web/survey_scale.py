"""The survey's scales, drawn as HTML (viser has no row of buttons that shows a choice; see
``pages.py``), and the unanswered items named as the page names them."""

from __future__ import annotations

import html
import json
from collections.abc import Sequence

from study_server.server.protocol import SurveyItem

BLUE = "#228be6"  # viser's (Mantine's) blue, as its own buttons have it


def likert_html(item: SurveyItem, chosen: int | None) -> str:
    """One item's scale: a row of buttons 1..scale, ``chosen`` filled (``aria-pressed``), the
    protocol's anchors under its two ends. A click calls ``window.__aveSurvey`` (``Pages``)."""
    buttons = []
    for v in range(1, item.scale + 1):
        on = v == chosen
        style = (
            f"flex:1 1 0;min-width:0;height:34px;border-radius:4px;font-size:15px;cursor:pointer;"
            f"border:2px solid {BLUE};font-weight:{700 if on else 500};"
            f"background:{BLUE if on else '#fff'};color:{'#fff' if on else BLUE}"
        )
        click = html.escape(f"window.__aveSurvey({json.dumps(item.id)}, {v})", quote=True)
        buttons.append(
            f'<button type="button" aria-pressed="{str(on).lower()}" style="{style}" '
            f'onclick="{click}">{v}</button>'
        )
    lo, hi = (html.escape(a) for a in item.anchors)
    return (
        '<div style="padding:0 12px 10px 12px">'
        f'<div style="display:flex;gap:5px">{"".join(buttons)}</div>'
        '<div style="display:flex;justify-content:space-between;font-size:12px;color:#495057;'
        f'margin-top:3px"><span>1 = {lo}</span><span>{item.scale} = {hi}</span></div></div>'
    )


def missing_items(items: Sequence[SurveyItem], answers: dict[str, int]) -> str:
    """The unanswered items by their number on the page, e.g. "4, 9 and 16"; with only a few
    missing, each with the start of its text (per-copilot items repeat, so with its copilot)."""
    missing = [(n, it) for n, it in enumerate(items, 1) if it.id not in answers]
    if len(missing) > 3:
        nums = [str(n) for n, _ in missing]
        return ", ".join(nums[:-1]) + " and " + nums[-1]
    out = []
    for n, it in missing:
        short = it.text if len(it.text) <= 48 else it.text[:45].rstrip() + "..."
        out.append(f"{n} ({f'copilot {it.about}: ' if it.about else ''}{short})")
    return ", ".join(out)
