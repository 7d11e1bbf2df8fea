"""A participant's page without a browser: viser's websocket protocol spoken by the `websockets`
client with viser's own message classes (``viser_internals.messages``), sending what
``keys.js`` sends.

The server's frames are decoded as viser's client does (two little-endian sizes, the zstd-compressed
msgpack of ``{"messages": [...]}``, then raw buffers, which we never need); ours are a message's
``as_serializable_dict`` in msgpack, as the client's ``sendMessage`` packs them. From the server's
``RunJavascriptMessage``s the client learns the hidden key input's uuid (``attach``), answers pings,
confirms break pages and follows the measurement span (``segment``: an episode key while one plays,
"" in a break); from the scene's pose messages, the lander's pose. The one client of the wire:
``ws_participant.WsParticipant`` (the ``load`` bench's participants) is a ``PageClient``, and
``tests/test_gate.py`` and the bench's ``abuse`` section use it for scripted participants and for
clients that send what no page would; ``MonitorPage`` is the experimenter's monitor page
(``tests/test_monitor_gate.py``, the ``abuse`` section's monitor abuser).
"""

from __future__ import annotations

import asyncio
import json
import math
import re
import time
from typing import Any

import msgspec
import viser
import websockets
import zstandard
from websockets.asyncio.client import ClientConnection
from websockets.asyncio.client import connect as ws_connect
from websockets.typing import Origin, Subprotocol

from study_server.lander.keys import KEY_LEFT
from study_server.web.scene import CAMERA_Z, CENTER, fit_fov
from study_server.web.viser_internals import messages as _messages

SUBPROTOCOL = Subprotocol(f"viser-v{viser.__version__}")  # viser refuses any other version
_ATTACH = re.compile(r"__aveKeys\.attach\((\{.*?\})\);")
_PING = re.compile(r"__aveKeys\.ping\(([0-9.]+)\)")
_CONFIRM = re.compile(r"__aveKeys\.confirmShown\((\d+),")
_SEGMENT = re.compile(r"__aveKeys\.segment\((\"[^\"]*\")\)")
_MONITOR_KEY = re.compile(r'\}\)\s*\("([^"]+)"\);\s*$')  # monitor.js's closing call: its input
LANDER = "/lander"  # the scene node whose pose the page draws (web/scene.py)


def now_ms() -> float:
    """The page's clock, as keys.js reads it (``Date.now()``)."""
    return time.time() * 1e3


def ws_url(http_url: str) -> str:
    """The websocket address viser's client derives from the page's (query string dropped)."""
    base = http_url.split("?")[0].rstrip("/")
    return base.replace("https://", "wss://").replace("http://", "ws://")


def decode(raw: bytes) -> list[dict[str, Any]]:
    """The messages of one server frame."""
    size = int.from_bytes(raw[:8], "little")
    csize = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16 : 16 + csize], max_output_size=size)
    return msgspec.msgpack.decode(inner)["messages"]


def encode(message: _messages.Message) -> bytes:
    return msgspec.msgpack.encode(message.as_serializable_dict())


def camera_message(width: int, height: int) -> _messages.ViewerCameraMessage:
    """The camera a page reports: where the app put it (web/scene.py), looking down -z."""
    return _messages.ViewerCameraMessage(
        wxyz=(0.0, 1.0, 0.0, 0.0), position=(CENTER[0], CENTER[1], CAMERA_Z),
        fov=fit_fov(width / height), near=1.0, far=500.0, image_height=height,
        image_width=width, look_at=(CENTER[0], CENTER[1], 0.0), up_direction=(0.0, 1.0, 0.0),
    )  # fmt: skip


class PageClient:
    """One page's websocket. ``connect`` opens it; the page says hello with ``token`` once the
    server attaches the key bridge, answers pings and confirms breaks (each switchable), and
    follows the lander's pose in the scene. Subclasses react through ``on_message``."""

    def __init__(
        self,
        url: str,
        token: str | None = "",
        *,
        origin: str | None = None,
        answer_pings: bool = True,
        confirm_breaks: bool = True,
        forwarded_for: str | None = None,
        size: tuple[int, int] = (1600, 900),
        ua: str = "study-server page_client",
        query: dict[str, str] | None = None,
        ssl: Any = None,
    ):
        self.url = url
        self.ssl = ssl  # an ssl.SSLContext for a wss:// page (a front's own certificate)
        self.token = token  # None: never say hello (an idle page)
        self.query = query  # the page's URL parameters (the open link's), sent in its hello
        self.origin = origin
        self.answer_pings = answer_pings
        self.confirm_breaks = confirm_breaks
        # As if through the TLS proxy on the server's machine, for a page at this address.
        self.headers = {"X-Forwarded-For": forwarded_for} if forwarded_for else None
        self.size = size
        self.ua = ua
        self.ws: ClientConnection | None = None
        self.uuid: str | None = None  # the hidden key input's, from attach
        self.bits: dict[str, int] = {}
        self.seq = 0
        self.buttons: dict[str, str] = {}  # label -> uuid of the buttons on screen
        self.segment: str | None = None  # None until the server names a span
        self.break_id = 0  # the last break the server asked us to confirm
        self.shown_ms = 0.0
        self.frames = 0  # server frames received
        self.pings = 0
        self.pose: tuple[float, float, float] | None = None  # the lander's x, y, angle
        self._angle = 0.0
        self.attached = asyncio.Event()
        self.closed = asyncio.Event()
        self._reader: asyncio.Task | None = None
        self._tasks: set[asyncio.Task] = set()

    async def connect(self, open_timeout: float = 10.0) -> PageClient:
        self.ws = await ws_connect(
            ws_url(self.url),
            subprotocols=[SUBPROTOCOL],
            origin=Origin(self.origin) if self.origin else None,
            max_size=None,
            compression=None,
            open_timeout=open_timeout,
            additional_headers=self.headers,
            **({"ssl": self.ssl} if self.ssl is not None else {}),
        )
        self._reader = asyncio.create_task(self._read())
        # viser makes a client of a connection (and runs the app's connect callback) on its
        # first camera message, as the page sends it once its canvas exists.
        await self.ws.send(encode(camera_message(*self.size)))
        return self

    async def _read(self) -> None:
        assert self.ws is not None
        try:
            async for raw in self.ws:
                self.frames += 1
                if isinstance(raw, bytes):
                    for m in decode(raw):
                        self._on(m)
                        self.on_message(m)
        except websockets.ConnectionClosed:
            pass
        finally:
            self.closed.set()

    def later(self, coro: Any) -> None:
        """Run ``coro`` as its own task (messages are handled in order, sends need not wait)."""
        task = asyncio.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def on_message(self, m: dict[str, Any]) -> None:
        """Called with each server message, after this class has taken what it needs."""

    def _on(self, m: dict[str, Any]) -> None:
        kind = m.get("type")
        if kind == "GuiButtonMessage":
            self.buttons[m["props"]["label"]] = m["uuid"]
        elif kind == "GuiRemoveMessage":
            self.buttons = {k: v for k, v in self.buttons.items() if v != m.get("uuid")}
        elif kind == "SetOrientationMessage" and m.get("name") == LANDER:
            w, _, _, z = m["wxyz"]  # a turn about z (scene.quat_z); sent before the position
            self._angle = 2.0 * math.atan2(float(z), float(w))
        elif kind == "SetPositionMessage" and m.get("name") == LANDER:
            x, y, _ = m["position"]
            self.pose = (float(x), float(y), self._angle)
        elif kind == "RunJavascriptMessage":
            source = m["source"]
            if (a := _ATTACH.search(source)) is not None:
                bridge = json.loads(a.group(1))
                self.uuid, self.bits = bridge["uuid"], bridge.get("bits", {})
                self.attached.set()
                if self.token is not None:
                    width, height = self.size
                    extra = {"q": self.query} if self.query is not None else {}
                    self.later(self.send("hello", token=self.token, nav="navigate",
                                         width=width, height=height, ua=self.ua,
                                         **extra))  # fmt: skip
            for p in _PING.finditer(source):
                self.pings += 1
                if self.answer_pings:
                    self.later(self.send("pong", sent=float(p.group(1))))
            for c in _CONFIRM.finditer(source):
                self.break_id = int(c.group(1))
                if self.confirm_breaks:
                    self.shown_ms = now_ms()
                    self.later(self.send("shown", id=self.break_id, t=self.shown_ms))
            for s in _SEGMENT.finditer(source):
                self.segment = json.loads(s.group(1))

    async def send(self, kind: str, **fields: Any) -> None:
        """One payload as keys.js sends it: a fresh seq, the page clock (overridable)."""
        self.seq += 1
        payload = {"k": kind, "seq": self.seq, "t": now_ms(), **fields}
        await self.send_value(json.dumps(payload))

    async def send_value(self, value: str) -> None:
        """Write ``value`` into the hidden key input, whatever it holds."""
        await self.attached.wait()
        assert self.ws is not None and self.uuid is not None
        msg = _messages.GuiUpdateMessage(uuid=self.uuid, updates={"value": value})
        await self.ws.send(encode(msg))

    async def press(self, uuid: str) -> None:
        """Click the button ``uuid`` as viser's page does."""
        assert self.ws is not None
        await self.ws.send(encode(_messages.GuiUpdateMessage(uuid=uuid, updates={"value": True})))

    async def click(self, label: str, timeout: float = 30.0) -> None:
        """Press the button ``label`` once it is on screen."""
        deadline = time.monotonic() + timeout
        while label not in self.buttons:
            if time.monotonic() > deadline or self.closed.is_set():
                raise TimeoutError(f"no button {label!r} on the page")
            await asyncio.sleep(0.02)
        await self.press(self.buttons[label])

    async def play(self, stop: asyncio.Event, keys_every_s: float = 0.2) -> None:
        """Start every episode as soon as the server takes it (Space after the break is
        confirmed) and tap Left now and then while it plays, until ``stop``."""
        mask = 0
        while not stop.is_set() and not self.closed.is_set():
            now = now_ms()
            if self.segment == "" and mask:  # a break: let go first (a deliberate start)
                mask = 0
                await self.send("keys", mask=0, t=now, te=now)
            elif self.segment == "" and self.break_id and now > self.shown_ms:
                await self.send("start", t=now, te=now)
            elif self.segment:
                mask = KEY_LEFT if mask == 0 else 0
                await self.send("keys", mask=mask, t=now, te=now)
            try:
                await asyncio.wait_for(stop.wait(), keys_every_s)
            except TimeoutError:
                pass

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()
        if self._reader is not None:
            await self._reader


class MonitorPage(PageClient):
    """The experimenter's monitor page (``web/monitor.py``) without a browser: learns the hidden
    key input's uuid from monitor.js (``attached``) and sends what it sends, once, with
    ``send_key``."""

    def _on(self, m: dict[str, Any]) -> None:
        super()._on(m)
        if m.get("type") == "RunJavascriptMessage":
            found = _MONITOR_KEY.search(m["source"])
            if found is not None:
                self.uuid = found.group(1)
                self.attached.set()

    async def send_key(self, key: str, watch: str = "") -> None:
        await self.send_value(json.dumps({"k": key, "w": watch}))
