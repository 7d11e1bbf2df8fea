"""Server side of the browser key bridge (the browser side is ``web_assets/keys.js``).

viser 1.1.1 has no key-event API. Each client gets a hidden, client-scoped text input; the server
queues ``keys.js`` to that one client as a ``RunJavascriptMessage`` together with the input's
uuid, and the page then writes JSON payloads into the input with
``window.__viserMutable.sendMessage(GuiUpdateMessage)``. The input's ``on_update`` callback is
``async`` so viser runs it on its event loop, in arrival order (plain callbacks go to a thread
pool and may reorder); it must stay trivial: parse, stamp the receipt time, hand over.
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import viser
from viser import _messages  # internal: RunJavascriptMessage (viser is pinned exactly)

from study_server.lander.keys import ALL_KEYS, KEY_CODES
from study_server.paths import WEB_ASSETS
from study_server.server.device import DeviceReport
from study_server.web.page_reports import parse_device_report, parse_query

KEYS_JS = WEB_ASSETS / "keys.js"
KINDS = ("hello", "keys", "start", "pong", "shown", "page", "stats", "device")
# "page" states: visibility ("hidden", "visible"), window focus ("blurred", "focused"), and
# "leaving" (pagehide: the page is being closed, reloaded or navigated away).
PAGE_STATES = ("hidden", "visible", "blurred", "focused", "leaving")
NAVIGATION_TYPES = ("navigate", "reload", "back_forward", "prerender")
MAX_TOKEN_CHARS = 200


@dataclass(frozen=True)
class KeyMessage:
    """One payload from the page, parsed and checked (the page is not trusted)."""

    kind: str  # one of KINDS
    seq: int  # the page's counter, +1 per payload; restarts at 1 on a page reload
    client_ms: float  # page clock, ms since the epoch, when the key event happened
    server_ms: float  # server clock, ms since the epoch, when the payload arrived
    mask: int = 0  # "keys": the held-key mask
    token: str = ""  # "hello": the participant token from the link (?p=...), may be ""
    event_ms: float | None = None  # "keys"/"start": the key event's own timestamp (page clock)
    sent_ms: float | None = None  # "pong": the server time the ping carried
    extra: dict[str, Any] = field(default_factory=dict)  # "hello": window size, user agent, nav
    break_id: int = 0  # "shown": the break page the page reports on screen
    state: str = ""  # "page": one of PAGE_STATES
    frames: int = 0  # "stats": animation frames drawn in the last ``span_ms`` of page time
    span_ms: float = 0.0  # "stats"
    hidden_ms: float = 0.0  # "stats": how much of ``span_ms`` the page was hidden
    segment: str = ""  # "stats": the span the server named (an episode key, "" between them)
    query: dict[str, str] = field(default_factory=dict)  # "hello": the page's URL parameters
    device: DeviceReport | None = None  # "device": what the device check measured


def parse_payload(value: str, server_ms: float) -> KeyMessage | None:
    """The KeyMessage in a hidden-input value, or None when it is not one of ours."""
    try:
        data = json.loads(value)
    except (ValueError, TypeError):
        return None
    if not isinstance(data, dict) or data.get("k") not in KINDS:
        return None
    seq, t = data.get("seq"), data.get("t")
    if not isinstance(seq, int) or isinstance(seq, bool) or not _finite(t):
        return None
    kind = data["k"]
    mask = data.get("mask", 0)
    if kind == "keys" and (not isinstance(mask, int) or isinstance(mask, bool)):
        return None
    token = data.get("token", "")
    token = token[:MAX_TOKEN_CHARS] if isinstance(token, str) else ""
    sent, te = data.get("sent"), data.get("te")
    extra = {k: data[k] for k in ("width", "height", "ua") if k in data}
    if data.get("nav") in NAVIGATION_TYPES:
        extra["nav"] = data["nav"]
    break_id, state = data.get("id", 0), data.get("state", "")
    frames, span, hidden = data.get("frames", 0), data.get("ms", 0.0), data.get("hidden_ms", 0.0)
    if kind == "shown" and not (_count(break_id) and break_id > 0):
        return None
    if kind == "page" and state not in PAGE_STATES:
        return None
    segment = data.get("ep", "")
    if kind == "stats" and not (
        _count(frames) and _span(span) and _span(hidden) and _segment(segment)
    ):
        return None
    device = parse_device_report(data) if kind == "device" else None
    if kind == "device" and device is None:
        return None
    return KeyMessage(
        kind=kind,
        seq=seq,
        client_ms=float(t),
        server_ms=server_ms,
        mask=int(mask) & ALL_KEYS if kind == "keys" else 0,
        token=token.strip() if kind == "hello" else "",
        event_ms=float(te) if _finite(te) else None,
        sent_ms=float(sent) if kind == "pong" and _finite(sent) else None,
        extra=extra,
        break_id=break_id if kind == "shown" else 0,
        state=state if kind == "page" else "",
        frames=frames if kind == "stats" else 0,
        span_ms=float(span) if kind == "stats" else 0.0,
        hidden_ms=min(float(hidden), float(span)) if kind == "stats" else 0.0,
        segment=segment if kind == "stats" else "",
        query=parse_query(data.get("q")) if kind == "hello" else {},
        device=device,
    )


def _finite(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _count(x: object) -> bool:
    """A non-negative integer (not a bool)."""
    return isinstance(x, int) and not isinstance(x, bool) and x >= 0


def _segment(x: object) -> bool:
    """A span name the server gave: "" or an episode key (letters and digits, short)."""
    return isinstance(x, str) and len(x) <= 32 and x.isascii() and (x == "" or x.isalnum())


def _span(x: object) -> bool:
    """A finite, non-negative number of milliseconds."""
    return _finite(x) and x >= 0


@functools.cache
def _keys_js() -> str:
    return KEYS_JS.read_text(encoding="utf-8")


def run_js(client: viser.ClientHandle, source: str) -> None:
    """Run ``source`` in this one client's page (viser internals, pinned)."""
    client._websock_connection.queue_message(_messages.RunJavascriptMessage(source=source))
    client.flush()


class KeyBridge:
    """The key channel of one connected client.

    ``handler`` is called on viser's event loop for every payload, in order: it must return at
    once (set a value, queue work for another thread).
    """

    def __init__(self, client: viser.ClientHandle, handler: Callable[[KeyMessage], None]):
        self.client = client
        self._handler = handler
        # Hidden: never drawn, but its uuid is a valid target for the page's GuiUpdateMessages.
        self._input = client.gui.add_text("keys", "", visible=False)
        self._input.on_update(self._on_update)
        self.uuid = self._input._impl.uuid  # internal, pinned viser
        # The key bits travel with the attach call: keys.js defines none of its own.
        cfg = json.dumps({"uuid": self.uuid, "bits": KEY_CODES})
        attach = f"window.__aveKeys.attach({cfg});"
        run_js(client, _keys_js() + "\n" + attach)

    async def _on_update(self, event: viser.GuiEvent) -> None:
        msg = parse_payload(self._input.value, time.time() * 1e3)
        if msg is not None:
            self._handler(msg)

    def confirm_shown(self, break_id: int, needles: list[str]) -> None:
        """Ask the page to report break ``break_id`` once a dialog showing every one of
        ``needles`` is painted (the answer is a "shown" payload)."""
        args = f"{int(break_id)}, {json.dumps(needles)}"
        run_js(self.client, f"window.__aveKeys && window.__aveKeys.confirmShown({args});")

    def segment(self, name: str) -> None:
        """Start the page's span of measurement ``name`` (an episode key; "" ends one)."""
        run_js(self.client, f"window.__aveKeys && window.__aveKeys.segment({json.dumps(name)});")

    def ping(self) -> None:
        """Ask the page for a pong carrying our clock; the pong's arrival gives the round trip."""
        run_js(self.client, f"window.__aveKeys && window.__aveKeys.ping({time.time() * 1e3:.3f});")

    def remember_token(self, token: str) -> None:
        """Put a typed participant code into the page's URL (?p=...) so a reload resumes."""
        run_js(self.client, f"window.__aveKeys && window.__aveKeys.remember({json.dumps(token)});")

    def remove(self) -> None:
        self._input.remove()
