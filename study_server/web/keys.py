"""Server side of the browser key bridge (the browser side is ``web_assets/keys.js``).

viser 1.1.1 has no key-event API. Each client gets a hidden, client-scoped text input; the server
runs ``keys.js`` in that one client's page (``viser_internals.run_js``) together with the input's
uuid, and the page then writes JSON payloads into the input with
``window.__viserMutable.sendMessage(GuiUpdateMessage)``. The input's ``on_update`` callback is
``async`` so viser runs it on its event loop, in arrival order (plain callbacks go to a thread
pool and may reorder); it must stay trivial: parse, stamp the receipt time, hand over.
"""

from __future__ import annotations

import functools
import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import viser

from study_server.lander.keys import ALL_KEYS, KEY_CODES
from study_server.paths import WEB_ASSETS
from study_server.server.device import DeviceReport
from study_server.web.page_reports import parse_device_report, parse_query
from study_server.web.viser_internals import gui_uuid, run_js

__all__ = ["BadPayload", "KeyBridge", "KeyMessage", "parse", "parse_payload", "run_js"]

log = logging.getLogger(__name__)

KEYS_JS = WEB_ASSETS / "keys.js"
KINDS = ("hello", "keys", "start", "pong", "shown", "page", "stats", "device")
# "page" states: visibility ("hidden", "visible"), window focus ("blurred", "focused"), and
# "leaving" (pagehide: the page is being closed, reloaded or navigated away).
PAGE_STATES = ("hidden", "visible", "blurred", "focused", "leaving")
# performance.getEntriesByType("navigation")[0].type, or "" where the browser has none.
NAVIGATION_TYPES = ("navigate", "reload", "back_forward", "prerender", "")

# What a page message may hold: anything outside these is not from keys.js and the whole message
# is dropped (parse_payload), so no value the page sends can overflow a column, an array or a
# log line further on.
# The hidden input's whole value: the largest real payload, a hello, is well under 1 kB.
MAX_PAYLOAD_CHARS = 4096
# seq: keys.js adds 1 per payload (4 hours at 100 per second is 1.4e6); it goes into the
# episode's int64 key_seq column (10**20 raised OverflowError at the episode's end) and
# ClientApp.detach's own release uses 2**31 - 1, which must stay above every page's.
MAX_SEQ = 2**31 - 2
# t, te, sent: page clock in ms since the epoch; ECMAScript dates end at 8.64e15 ms, so no
# browser clock, however wrong, reads more (and none reads less than 0 since 1970).
MAX_CLIENT_MS = 8.64e15
# hello: the window's inner size in CSS pixels (the largest display walls are ~20k wide).
MAX_WINDOW_PX = 100_000
# hello: navigator.userAgent is 100-300 characters; it is recorded in browser_connected.
MAX_UA_CHARS = 1024
# hello: the link's code (?p=...); store.create makes 22 characters, a typed code goes through
# submit_code instead; a longer value is not a code but something else pasted.
MAX_TOKEN_CHARS = 200
# shown: the break id the server gave (Session counts breaks from 1; a study has tens).
MAX_BREAK_ID = 2**31 - 2
# stats: one report spans the time since the last one, a second normally; a hidden page's timers
# are throttled, but no report can span more than a day (the protocol caps a session at less).
MAX_SPAN_MS = 86_400_000.0
# stats: frames drawn per second of span; the fastest displays refresh at 500 Hz, so a report
# claiming more frames than MAX_FPS * span (+1) counted something else.
MAX_FPS = 1000
MAX_SEGMENT_CHARS = 32  # stats: an episode key such as b1e02a1, or ""
PINGS_OUTSTANDING = 16  # pings awaiting their pong: 8 s of play, or a bench's burst


class BadPayload(ValueError):
    """A page message that does not fit (the reason names the field, never its value)."""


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
    query: dict[str, str | None] = field(default_factory=dict)  # "hello": the URL parameters
    cookie: str = ""  # "hello": the open link's cookie of this browser (open_link.COOKIE), or ""
    long_token: bool = False  # "hello": the link's code was longer than MAX_TOKEN_CHARS (cut)
    stopped: bool = False  # "hello": the page reached the wrong-code limit before (bridge.stop)
    device: DeviceReport | None = None  # "device": what the device check measured


def parse_payload(value: str, server_ms: float) -> KeyMessage | None:
    """The KeyMessage in a hidden-input value, or None when it is not one of ours."""
    try:
        return parse(value, server_ms)
    except BadPayload:
        return None


def parse(value: object, server_ms: float) -> KeyMessage:
    """The KeyMessage in a hidden-input value; ``BadPayload`` naming the first field that does
    not fit (type, range or length: the module's MAX_* constants)."""
    if not isinstance(value, str) or len(value) > MAX_PAYLOAD_CHARS:
        raise BadPayload(f"not a string of at most {MAX_PAYLOAD_CHARS} characters")
    try:
        data = json.loads(value)
    except (ValueError, RecursionError):  # RecursionError: deeply nested arrays
        raise BadPayload("not JSON") from None
    if not isinstance(data, dict) or data.get("k") not in KINDS:
        raise BadPayload("not one of the page's kinds")
    kind = data["k"]
    seq = _int(data, "seq", 0, MAX_SEQ)
    t = _ms(data, "t")
    te = _ms(data, "te") if "te" in data else None
    fields: dict[str, Any] = {}
    if kind == "keys":
        fields["mask"] = _int(data, "mask", 0, ALL_KEYS)
    elif kind == "hello":
        token = data.get("token", "")
        if not isinstance(token, str) or len(token) > MAX_TOKEN_CHARS:
            raise BadPayload(f"token: not a string of at most {MAX_TOKEN_CHARS} characters")
        fields["token"] = token.strip()
        extra: dict[str, Any] = {}
        for k in ("width", "height"):
            if k in data:
                extra[k] = _int(data, k, 0, MAX_WINDOW_PX)
        if "ua" in data:
            if not isinstance(data["ua"], str) or len(data["ua"]) > MAX_UA_CHARS:
                raise BadPayload(f"ua: not a string of at most {MAX_UA_CHARS} characters")
            extra["ua"] = data["ua"]
        if data.get("nav", "") not in NAVIGATION_TYPES:
            raise BadPayload("nav: not a navigation type")
        if data.get("nav"):
            extra["nav"] = data["nav"]
        fields["extra"] = extra
        fields["query"] = parse_query(data.get("q"))
        cookie = data.get("ck", "")
        if not isinstance(cookie, str) or len(cookie) > MAX_TOKEN_CHARS:
            raise BadPayload(f"ck: not a string of at most {MAX_TOKEN_CHARS} characters")
        fields["cookie"] = cookie
        for name, key in (("long_token", "long"), ("stopped", "stopped")):
            if not isinstance(data.get(key, False), bool):
                raise BadPayload(f"{key}: not true or false")
            fields[name] = data.get(key, False)
    elif kind == "pong":
        fields["sent_ms"] = _ms(data, "sent")
    elif kind == "shown":
        fields["break_id"] = _int(data, "id", 1, MAX_BREAK_ID)
    elif kind == "page":
        if data.get("state") not in PAGE_STATES:
            raise BadPayload("state: not a page state")
        fields["state"] = data["state"]
    elif kind == "stats":
        span = _number(data, "ms", 0.0, MAX_SPAN_MS)
        hidden = _number(data, "hidden_ms", 0.0, MAX_SPAN_MS)
        fields["frames"] = _int(data, "frames", 0, int(MAX_FPS * span / 1e3) + 1)
        segment = data.get("ep", "")
        if not _segment(segment):
            raise BadPayload("ep: not an episode key")
        # A report's hidden time can only be part of its span (the page counts both).
        fields.update(span_ms=span, hidden_ms=min(hidden, span), segment=segment)
    elif kind == "device":
        device = parse_device_report(data)
        if device is None:
            raise BadPayload("device: not a device report")
        fields["device"] = device
    return KeyMessage(kind=kind, seq=seq, client_ms=t, server_ms=server_ms, event_ms=te, **fields)


def _int(data: dict, key: str, lo: int, hi: int) -> int:
    x = data.get(key)
    if not isinstance(x, int) or isinstance(x, bool) or not lo <= x <= hi:
        raise BadPayload(f"{key}: not an integer in [{lo}, {hi}]")
    return x


def _number(data: dict, key: str, lo: float, hi: float) -> float:
    x = data.get(key)
    # Compared as they are (an int of any size compares exactly with a float; NaN with nothing):
    # float(10**400) would itself raise OverflowError.
    if not isinstance(x, int | float) or isinstance(x, bool) or not lo <= x <= hi:
        raise BadPayload(f"{key}: not a number in [{lo:g}, {hi:g}]")
    return float(x)


def _ms(data: dict, key: str) -> float:
    return _number(data, key, 0.0, MAX_CLIENT_MS)


def _segment(x: object) -> bool:
    """A span name the server gave: "" or an episode key (letters and digits, short)."""
    return (
        isinstance(x, str)
        and len(x) <= MAX_SEGMENT_CHARS
        and x.isascii()
        and (x == "" or x.isalnum())
    )


@functools.cache
def _keys_js() -> str:
    return KEYS_JS.read_text(encoding="utf-8")


class KeyBridge:
    """The key channel of one connected client.

    ``handler`` is called on viser's event loop for every payload, in order: it must return at
    once (set a value, queue work for another thread).
    """

    def __init__(self, client: viser.ClientHandle, handler: Callable[[KeyMessage], None]):
        self.client = client
        self._handler = handler
        self.dropped = 0  # page messages that did not fit (parse), on viser's event loop
        # Our pings the page has not answered yet (ping runs on the client's worker, the pong
        # on viser's event loop); older ones than these are lost (2 pings a second in play).
        self._pings: deque[float] = deque(maxlen=PINGS_OUTSTANDING)
        self._pings_lock = threading.Lock()
        # Hidden: never drawn, but its uuid is a valid target for the page's GuiUpdateMessages.
        self._input = client.gui.add_text("keys", "", visible=False)
        self._input.on_update(self._on_update)
        self.uuid = gui_uuid(self._input)
        # The key bits travel with the attach call: keys.js defines none of its own.
        cfg = json.dumps({"uuid": self.uuid, "bits": KEY_CODES})
        attach = f"window.__aveKeys.attach({cfg});"
        run_js(client, _keys_js() + "\n" + attach)

    async def _on_update(self, event: viser.GuiEvent) -> None:
        try:
            msg = parse(self._input.value, time.time() * 1e3)
        except BadPayload as e:
            self.dropped += 1
            if self.dropped == 1:  # once per client: a flood of them must not flood the log
                log.warning(
                    "client %s: page message dropped (%s); later ones are only counted",
                    self.client.client_id, e,
                )  # fmt: skip
            return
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
        sent = round(time.time() * 1e3, 3)  # what the page reads back from the decimals below
        with self._pings_lock:
            self._pings.append(sent)
        run_js(self.client, f"window.__aveKeys && window.__aveKeys.ping({sent:.3f});")

    def answers(self, sent_ms: float | None) -> bool:
        """A pong answers one of our pings (each once): only then is it a round trip. Any other
        pong, forged or repeated, measures nothing and is ignored, so no page can make the
        server record (fsync) or keep anything per message it sends."""
        with self._pings_lock:
            if sent_ms in self._pings:
                self._pings.remove(sent_ms)
                return True
            return False

    def stop(self) -> None:
        """This page reached the wrong-code limit: its reconnects say so in their hello
        (``KeyMessage.stopped``) until it is loaded anew."""
        run_js(self.client, "window.__aveKeys && window.__aveKeys.stop();")

    def remember_token(self, token: str) -> None:
        """Put a typed participant code into the page's URL (?p=...) so a reload resumes."""
        run_js(self.client, f"window.__aveKeys && window.__aveKeys.remember({json.dumps(token)});")

    def remove(self) -> None:
        self._input.remove()
