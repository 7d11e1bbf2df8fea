"""The open link on the page: what a participant reads when the link cannot take them in, the
recruiting platform's codes on the last pages, and the done page's way back to the platform
(``server/open_link.py`` finds or creates the participant; ``server/recruitment.py`` holds the
protocol's ``[recruitment]`` table)."""

from __future__ import annotations

import json
from typing import Any

from study_server.server.open_link import COOKIE
from study_server.server.recruitment import RecruitmentSpec
from study_server.web.keys import run_js

PLATFORM_NAMES = {"prolific": "Prolific", "custom": ""}
# The page each refused arrival shows (Arrival.kind), as (title, text); {id_param} is filled in.
ARRIVAL_PAGES = {
    "closed": (
        "Study link not open",
        "**This study link is not open.** Please check that you opened the whole link the "
        "recruiting site gave you. If you were given a personal link (ending in `?p=...`), "
        "please open that one.",
    ),
    "bad_id": (
        "Study link incomplete",
        "**This study link is incomplete.** It must carry your ID from the recruiting site "
        "(`{id_param}`), and that part is missing or not in the expected form. Please open the "
        "study again from the recruiting site's page, without changing the link.",
    ),
    "busy": (
        "Please try again shortly",
        "**Many people are starting the study right now.** Please wait a minute, then reload "
        "this page.",
    ),
    "full": (
        "Study full",
        "**This study is not taking new participants any more.** Thank you for your interest; "
        "please return to the recruiting site.",
    ),
    "elsewhere": (
        "Session open elsewhere",
        "**This session is already open in another browser.** Please go on in the browser "
        "where you started it. If you did not start this study before, please contact the "
        "experimenter through the recruiting site.",
    ),
    "unavailable": (
        "Session unavailable",
        "**Your session cannot be opened right now.** Please contact the experimenter through "
        "the recruiting site; nothing you have done so far is lost.",
    ),
}
KIND_WORDS = {
    "completion": "completion code",
    "screened_out": "code",
    "withdrawn": "code",
    "abandoned": "code",
    "timed_out": "code",
}
# The code shown on each terminal page (a phase, or the page shown for one).
PHASE_CODES = {
    "done": "completion",
    "screened_out": "screened_out",
    "withdrawn": "withdrawn",
    "abandoned": "abandoned",
    "timed_out": "timed_out",
}


def arrival_page(kind: str, id_param: str) -> tuple[str, str]:
    title, text = ARRIVAL_PAGES[kind]
    return title, text.replace("{id_param}", id_param or "the ID")


def code_text(spec: RecruitmentSpec | None, page: str) -> str:
    """The platform's code (and a link back) on the terminal page ``page``; "" if none."""
    kind = PHASE_CODES.get(page)
    code = spec.code(kind) if spec is not None and kind is not None else None
    if code is None:
        return ""
    name = PLATFORM_NAMES.get(spec.platform) or "the recruiting site"
    text = f"Your {KIND_WORDS[kind]} for {name} is **{code}**."
    url = spec.url(kind)
    if url is not None:
        # No automatic redirect: the done page's debrief stays readable, and a participant who
        # closes it has the code (issue 27). Every sentence starts with a capital.
        text += f" [Return to {name}]({url}) or enter the code there."
    else:
        text += f" Please enter it on {name}."
    return text


def return_button(spec: RecruitmentSpec | None) -> tuple[str, str] | None:
    """(label, address) of the done page's button back to the platform; None without a
    completion URL."""
    url = spec.url("completion") if spec is not None else None
    if url is None:
        return None
    return f"Return to {PLATFORM_NAMES.get(spec.platform) or 'the recruiting site'}", url


def remember_arrival(client: Any, cookie: str) -> None:
    """The open link's secret cookie in this browser (``open_link.COOKIE``): with it, this
    browser (and no other) resumes the participant through the open link again. Strict
    same-site, the whole site's path, 30 days; Secure on https."""
    value = json.dumps(f"{COOKIE}={cookie}; path=/; max-age=2592000; SameSite=Strict")
    secure = "(window.location.protocol === 'https:' ? '; Secure' : '')"
    run_js(client, f"document.cookie = {value} + {secure};")


def remember_own_link(client: Any, token: str) -> None:
    """The page's address becomes the participant's own link (``?p=<token>``, the recruiting
    parameters gone), so a reload resumes them."""
    run_js(client, f"window.history.replaceState(null, '', '?p=' + {json.dumps(token)});")


def redirect(client: Any, url: str) -> None:
    """Send the page to ``url`` (the done page's button: the participant asked for it)."""
    run_js(client, f"window.location.assign({json.dumps(url)});")
