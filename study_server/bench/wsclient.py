"""A participant's page without a browser: a websocket client that speaks viser's protocol.

``WsParticipant`` connects to a running ``study-server serve`` the way viser's page does (the
``viser-v<version>`` subprotocol; the server's batches are 16 header bytes, zstd-compressed
msgpack, then raw buffers) and sends what ``web_assets/keys.js`` sends, as ``GuiUpdateMessage``s
to the hidden key input whose uuid the server's ``attach({uuid, bits})`` call names: ``hello``
with the token, ``keys`` on every change of the held mask, ``start`` on the break page, ``shown``
when asked to confirm a break (``confirmShown``), ``pong`` for each ``ping`` and ``stats`` once a
second. Buttons are clicked as viser's page clicks them (``{"value": true}`` to the button's uuid):
"I agree" on consent, "Start practice" on the instructions. Nothing is rendered; the scene
updates of the lander are read, and a scripted pilot (``HoverPilot``: it hovers, so episodes run
to their step limit, the costliest case) decides the keys from them at 50 Hz.

The link is opened first as a browser would (``follow_link``: the entry port of ``serve
--workers`` redirects it to the participant's worker). It plays episode after episode until
told to stop; the survey is not filled in. ``python -m
study_server.bench.wsclient --url URL --token T [--token T2 ...] --seconds S`` runs several in one
process (the ``load`` bench runs it beside the server, so the server's figures are its own) and
prints one JSON line when all are playing (``{"all_playing": unix time}``) and one at the end
(``{"end": unix time, "participants": [per-participant counts]}``).
"""

from __future__ import annotations

import argparse
import asyncio
import http.client
import json
import math
import re
import sys
import time
import urllib.parse
from dataclasses import asdict, dataclass, field
from typing import Any

import msgpack
import viser
import websockets
import zstandard
from viser import _messages  # viser is pinned exactly: its message classes are the protocol

from study_server.lander.keys import KEY_LEFT, KEY_RIGHT, KEY_UP
from study_server.web.scene import CAMERA_Z, CENTER, fit_fov

HZ = 50.0
STATS_EVERY_S = 1.0
BUTTONS = ("I agree", "Start practice")  # clicked as soon as they are on the page
START_EVERY_S = 0.2  # on the break page, a start key this often until the episode runs
_ATTACH = re.compile(r"window\.__aveKeys\.attach\((\{.*?\})\);")
_CONFIRM = re.compile(r"__aveKeys\.confirmShown\((\d+),")
_PING = re.compile(r"__aveKeys\.ping\(([0-9.]+)\)")
_SEGMENT = re.compile(r"__aveKeys\.segment\((\"[^\"]*\")\)")
_BLOCK = re.compile(r"b(\d+)e")  # episode keys: b{block}e{episode:02d}a{attempt}


def now_ms() -> float:
    return time.time() * 1e3


def decode_batch(raw: bytes) -> list[dict[str, Any]]:
    """The messages of one server -> client websocket message (viser's hybrid wire format)."""
    inner_len = int.from_bytes(raw[0:8], "little")
    packed_len = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16 : 16 + packed_len], inner_len)
    return list(msgpack.unpackb(inner, raw=False, strict_map_key=False)["messages"])


def encode(message: _messages.Message) -> bytes:
    """One client -> server message, as viser's page packs it."""
    return msgpack.packb(message.as_serializable_dict(), use_bin_type=True)


def follow_link(url: str, token: str, hops: int = 3) -> str:
    """Where the participant's link ``url?p=token`` ends up (the page's address, no query)."""
    for _ in range(hops):
        parts = urllib.parse.urlsplit(url)
        conn = http.client.HTTPConnection(parts.hostname, parts.port or 80, timeout=30)
        try:
            conn.request("GET", f"/?p={urllib.parse.quote(token)}")
            resp = conn.getresponse()
            resp.read()
        finally:
            conn.close()
        if resp.status not in (301, 302, 303, 307, 308):
            return f"{parts.scheme}://{parts.netloc}/"
        url = urllib.parse.urljoin(url, resp.getheader("Location") or "/")
    raise RuntimeError(f"too many redirects from {url}")


def camera_message(width: int = 1600, height: int = 900) -> _messages.ViewerCameraMessage:
    """The camera a page reports: where the app put it (web/scene.py), looking down -z."""
    return _messages.ViewerCameraMessage(
        wxyz=(0.0, 1.0, 0.0, 0.0), position=(CENTER[0], CENTER[1], CAMERA_Z),
        fov=fit_fov(width / height), near=1.0, far=500.0, image_height=height,
        image_width=width, look_at=(CENTER[0], CENTER[1], 0.0), up_direction=(0.0, 1.0, 0.0),
    )  # fmt: skip


class HoverPilot:
    """Holds the lander level around ``height`` m with the main engine: episodes then last to
    their step limit. Reads only what the page shows (the lander's pose in each frame)."""

    def __init__(self, height: float = 7.0):
        self.height = height
        self._last: tuple[float, float, float] | None = None

    def keys(self, pose: tuple[float, float, float] | None) -> int:
        if pose is None:
            return 0
        x, y, angle = pose
        vy = 0.0 if self._last is None else (y - self._last[1]) * HZ
        self._last = pose
        mask = KEY_UP if y + 0.5 * vy < self.height else 0
        if angle > 0.08:  # tilted left (counter-clockwise): push right to turn back
            mask |= KEY_RIGHT
        elif angle < -0.08:
            mask |= KEY_LEFT
        return mask


@dataclass
class Counts:
    """What one participant's client saw and sent."""

    token_chars: int = 0
    frames: int = 0  # scene batches that moved the lander
    episodes_started: int = 0
    key_messages: int = 0
    starts_sent: int = 0
    pings: int = 0
    frame_gaps_ms: list[float] = field(default_factory=list)  # between lander updates, in play


class WsParticipant:
    """One participant's page (see the module docstring). ``run`` returns when ``stop`` is set."""

    def __init__(self, url: str, token: str, pilot: HoverPilot | None = None):
        self.url = url
        self.token = token
        self.pilot = pilot or HoverPilot()
        self.counts = Counts(token_chars=len(token))
        self.uuid: str | None = None
        self.bits: dict[str, int] = {}
        self.playing = asyncio.Event()  # set once an episode of a copilot block began
        self.buttons: dict[str, str] = {}  # uuid -> label of the buttons on the page
        self.segment = ""  # the episode key the page was told it shows ("" between episodes)
        self.pose: tuple[float, float, float] | None = None
        self._angle = 0.0
        self._seq = 0
        self._mask = 0
        self._shown = 0  # the last break confirmed
        self._shown_at = 0.0
        self._last_frame = 0.0
        self._ws: Any = None

    async def run(self, stop: asyncio.Event) -> Counts:
        # As a browser opening the link: the entry of ``serve --workers`` redirects it.
        url = await asyncio.to_thread(follow_link, self.url, self.token)
        async with websockets.connect(
            url.replace("http://", "ws://").replace("https://", "wss://"),
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
            compression=None,
            open_timeout=30,
        ) as ws:
            self._ws = ws
            # viser counts a client as connected (and runs the app's connect callback) at its
            # first camera message, as a page sends once its canvas exists.
            await self._send(camera_message())
            reader = asyncio.create_task(self._read())
            try:
                await self._act(stop)
            finally:
                reader.cancel()
                await asyncio.gather(reader, return_exceptions=True)
        return self.counts

    # ---- sending: exactly what keys.js and viser's page send ----
    async def _send(self, message: _messages.Message) -> None:
        await self._ws.send(encode(message))

    async def _payload(self, **payload: Any) -> None:
        if self.uuid is None:
            return
        self._seq += 1
        payload.setdefault("t", now_ms())
        payload["seq"] = self._seq
        value = json.dumps(payload)
        await self._send(_messages.GuiUpdateMessage(uuid=self.uuid, updates={"value": value}))

    async def _act(self, stop: asyncio.Event) -> None:
        period = 1.0 / HZ
        t0 = time.perf_counter()
        k = 0
        next_stats = next_start = 0.0
        while not stop.is_set():
            k += 1
            await asyncio.sleep(max(0.0, t0 + k * period - time.perf_counter()))
            now = time.monotonic()
            if self.segment:
                mask = self.pilot.keys(self.pose)
                if mask != self._mask:
                    self._mask = mask
                    self.counts.key_messages += 1
                    t = now_ms()
                    await self._payload(k="keys", mask=mask, t=t, te=t)
            elif self._mask:
                self._mask = 0  # the episode ended: keys.js keeps sending changes only
                await self._payload(k="keys", mask=0)
            elif self._shown and now >= next_start and now_ms() > self._shown_at:
                next_start = now + START_EVERY_S
                self.counts.starts_sent += 1
                t = now_ms()
                await self._payload(k="start", t=t, te=t)
            if now >= next_stats:
                next_stats = now + STATS_EVERY_S
                frames = int(STATS_EVERY_S * 60)  # a page drawing at 60 Hz, never hidden
                span = 1e3 * STATS_EVERY_S
                await self._payload(
                    k="stats", ep=self.segment, frames=frames, ms=span, hidden_ms=0.0
                )

    # ---- receiving ----
    async def _read(self) -> None:
        async for raw in self._ws:
            if isinstance(raw, str):
                continue
            for m in decode_batch(raw):
                await self._handle(m)

    async def _handle(self, m: dict[str, Any]) -> None:
        kind = m.get("type")
        if kind == "RunJavascriptMessage":
            await self._script(m["source"])
        elif kind == "GuiButtonMessage":
            label = (m.get("props") or {}).get("label")
            self.buttons[m["uuid"]] = label
            if label in BUTTONS:
                await self._send(
                    _messages.GuiUpdateMessage(uuid=m["uuid"], updates={"value": True})
                )
        elif kind == "GuiRemoveMessage":
            self.buttons.pop(m.get("uuid"), None)
        elif kind == "SetOrientationMessage" and m.get("name") == "/lander":
            w, _, _, z = m["wxyz"]  # a turn about z (scene.quat_z); sent before the position
            self._angle = 2.0 * math.atan2(float(z), float(w))
        elif kind == "SetPositionMessage" and m.get("name") == "/lander":
            x, y, _ = m["position"]
            self.pose = (float(x), float(y), self._angle)
            if self.segment:
                t = time.perf_counter()
                self.counts.frames += 1
                if self._last_frame:
                    self.counts.frame_gaps_ms.append((t - self._last_frame) * 1e3)
                self._last_frame = t

    async def _script(self, source: str) -> None:
        if "window.__aveKeys.attach(" in source:
            match = _ATTACH.search(source)
            if match:
                cfg = json.loads(match.group(1))
                self.uuid, self.bits = cfg["uuid"], cfg["bits"]
                await self._payload(k="hello", token=self.token, nav="navigate", width=1600,
                                    height=900, ua="study-server wsclient")  # fmt: skip
        if (match := _CONFIRM.search(source)) is not None:
            self._shown = int(match.group(1))
            self._shown_at = now_ms()
            await self._payload(k="shown", id=self._shown, t=self._shown_at)
        if (match := _PING.search(source)) is not None:
            self.counts.pings += 1
            await self._payload(k="pong", sent=float(match.group(1)))
        if (match := _SEGMENT.search(source)) is not None:
            self.segment = json.loads(match.group(1))
            self._last_frame = 0.0
            if self.segment:
                self.counts.episodes_started += 1
                self.pilot = type(self.pilot)()
                block = _BLOCK.match(self.segment)
                if block and int(block.group(1)) >= 1:  # a copilot block, not the practice
                    self.playing.set()


async def run_participants(url: str, tokens: list[str], seconds: float, timeout: float) -> dict:
    """Every token's participant at once; ``seconds`` of play once all of them are playing."""
    stop = asyncio.Event()
    parts = [WsParticipant(url, t) for t in tokens]
    tasks = [asyncio.create_task(p.run(stop)) for p in parts]

    async def all_playing() -> None:
        while not all(p.playing.is_set() for p in parts):
            for t in tasks:
                if t.done():
                    t.result()  # a page that failed: its error, now
                    raise RuntimeError("a participant's page closed before playing")
            await asyncio.sleep(0.1)

    try:
        await asyncio.wait_for(all_playing(), timeout)
    except TimeoutError:
        stop.set()
        await asyncio.gather(*tasks, return_exceptions=True)
        waiting = sum(not p.playing.is_set() for p in parts)
        raise SystemExit(
            f"error: {waiting} of {len(parts)} participants never started playing"
        ) from None
    print(json.dumps({"all_playing": time.time()}), flush=True)
    await asyncio.sleep(seconds)
    stop.set()
    results = await asyncio.gather(*tasks, return_exceptions=True)
    for r in results:
        if isinstance(r, BaseException):
            raise r
    return {"end": time.time(), "participants": [asdict(p.counts) for p in parts]}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", required=True, help="the server's address, http://host:port/")
    ap.add_argument("--token", action="append", required=True, help="a participant's token")
    ap.add_argument("--seconds", type=float, default=20.0, help="play this long once all play")
    ap.add_argument("--timeout", type=float, default=120.0, help="longest wait for all to play")
    args = ap.parse_args(argv)
    out = asyncio.run(run_participants(args.url, args.token, args.seconds, args.timeout))
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    sys.exit(main())
