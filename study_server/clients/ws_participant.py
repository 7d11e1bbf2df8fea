"""A participant's page without a browser: a websocket client that speaks viser's protocol.

``WsParticipant`` is a ``page_client.PageClient`` (viser's wire protocol, the key bridge's
``hello``, ``pong`` and ``shown``) that plays as a participant: it sends what
``web_assets/keys.js`` sends, ``keys`` on every change of the held mask, ``start`` on the break
page and ``stats`` once a second. It clicks "I agree" on consent and "Start practice" on the
instructions as soon as they show. Nothing is rendered; a scripted pilot (``HoverPilot``: it
hovers, so episodes run to their step limit, the costliest case) decides the keys at 50 Hz from
the lander's pose in the scene updates.

The link is opened first as a browser would (``follow_link``: the entry port of ``serve
--workers`` redirects it to the participant's worker). It plays episode after episode until
told to stop; the survey is not filled in. ``python -m study_server.clients.ws_participant
--url URL --token T [--token T2 ...] --seconds S [--cafile CERT]`` runs several in one process
(the ``load`` and ``hosts`` benches run it beside the server, so the server's figures are its
own) and prints one JSON line when all are playing (``{"all_playing": unix time}``) and one at
the end (``{"end": unix time, "participants": [per-participant counts]}``).
"""

from __future__ import annotations

import argparse
import asyncio
import http.client
import json
import re
import ssl
import sys
import time
import urllib.parse
from dataclasses import asdict, dataclass, field
from typing import Any

from study_server.clients.page_client import LANDER, PageClient, now_ms
from study_server.lander.keys import KEY_LEFT, KEY_RIGHT, KEY_UP

HZ = 50.0
STATS_EVERY_S = 1.0
BUTTONS = ("I agree", "Start practice")  # clicked as soon as they are on the page
START_EVERY_S = 0.2  # on the break page, a start key this often until the episode runs
_BLOCK = re.compile(r"b(\d+)e")  # episode keys: b{block}e{episode:02d}a{attempt}


def follow_link(url: str, token: str, hops: int = 4, context: ssl.SSLContext | None = None) -> str:
    """Where the participant's link ``url?p=token`` ends up (the page's address, no query):
    through the entry of ``serve --workers``, or a front's nginx (https) and its path
    prefixes."""
    for _ in range(hops):
        parts = urllib.parse.urlsplit(url)
        if parts.scheme == "https":
            conn: http.client.HTTPConnection = http.client.HTTPSConnection(
                parts.hostname, parts.port or 443, timeout=30, context=context
            )
        else:
            conn = http.client.HTTPConnection(parts.hostname, parts.port or 80, timeout=30)
        path = parts.path or "/"
        try:
            conn.request("GET", f"{path}?p={urllib.parse.quote(token)}")
            resp = conn.getresponse()
            resp.read()
        finally:
            conn.close()
        if resp.status not in (301, 302, 303, 307, 308):
            return f"{parts.scheme}://{parts.netloc}{path}"
        url = urllib.parse.urljoin(url, resp.getheader("Location") or "/").split("?")[0]
    raise RuntimeError(f"too many redirects from {url}")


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


class WsParticipant(PageClient):
    """One participant's page (see the module docstring). ``run`` returns when ``stop`` is set."""

    def __init__(
        self,
        url: str,
        token: str,
        pilot: HoverPilot | None = None,
        context: ssl.SSLContext | None = None,
    ):
        super().__init__(url, token, ua="study-server wsclient", ssl=context)
        self.pilot = pilot or HoverPilot()
        self.counts = Counts(token_chars=len(token))
        self.playing = asyncio.Event()  # set once an episode of a copilot block began
        self._mask = 0
        self._last_frame = 0.0

    async def run(self, stop: asyncio.Event) -> Counts:
        # As a browser opening the link: the entry of ``serve --workers`` redirects it.
        self.url = await asyncio.to_thread(follow_link, self.url, self.token, context=self.ssl)
        await self.connect(open_timeout=30)
        try:
            await self._act(stop)
        finally:
            await self.close()
        self.counts.pings = self.pings
        return self.counts

    async def _act(self, stop: asyncio.Event) -> None:
        period = 1.0 / HZ
        t0 = time.perf_counter()
        k = 0
        next_stats = next_start = 0.0
        while not stop.is_set() and not self.closed.is_set():
            k += 1
            await asyncio.sleep(max(0.0, t0 + k * period - time.perf_counter()))
            if not self.attached.is_set():
                continue  # keys.js sends nothing before the bridge is attached
            now = time.monotonic()
            if self.segment:
                mask = self.pilot.keys(self.pose)
                if mask != self._mask:
                    self._mask = mask
                    self.counts.key_messages += 1
                    t = now_ms()
                    await self.send("keys", mask=mask, t=t, te=t)
            elif self._mask:
                self._mask = 0  # the episode ended: keys.js keeps sending changes only
                await self.send("keys", mask=0)
            elif self.break_id and now >= next_start and now_ms() > self.shown_ms:
                next_start = now + START_EVERY_S
                self.counts.starts_sent += 1
                t = now_ms()
                await self.send("start", t=t, te=t)
            if now >= next_stats:
                next_stats = now + STATS_EVERY_S
                frames = int(STATS_EVERY_S * 60)  # a page drawing at 60 Hz, never hidden
                span = 1e3 * STATS_EVERY_S
                await self.send("stats", ep=self.segment or "", frames=frames, ms=span,
                                hidden_ms=0.0)  # fmt: skip

    def on_message(self, m: dict[str, Any]) -> None:
        kind = m.get("type")
        if kind == "GuiButtonMessage" and m["props"]["label"] in BUTTONS:
            self.later(self.press(m["uuid"]))
        elif kind == "SetPositionMessage" and self.segment and m.get("name") == LANDER:
            t = time.perf_counter()
            self.counts.frames += 1
            if self._last_frame:
                self.counts.frame_gaps_ms.append((t - self._last_frame) * 1e3)
            self._last_frame = t
        elif kind == "RunJavascriptMessage" and "__aveKeys.segment(" in m["source"]:
            self._last_frame = 0.0
            if self.segment:
                self.counts.episodes_started += 1
                self.pilot = type(self.pilot)()
                block = _BLOCK.match(self.segment)
                if block and int(block.group(1)) >= 1:  # a copilot block, not the practice
                    self.playing.set()


async def run_participants(
    url: str, tokens: list[str], seconds: float, timeout: float, cafile: str | None = None
) -> dict:
    """Every token's participant at once; ``seconds`` of play once all of them are playing.
    ``url`` may be one address or several, comma-separated: token ``i`` opens the ``i``-th
    (round robin); ``cafile``: the certificate an https front's is signed with."""
    stop = asyncio.Event()
    urls = url.split(",")
    context = ssl.create_default_context(cafile=cafile) if cafile else None
    parts = [WsParticipant(urls[i % len(urls)], t, context=context) for i, t in enumerate(tokens)]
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
    ap.add_argument("--cafile", help="trust this certificate (an https front's own)")
    args = ap.parse_args(argv)
    out = asyncio.run(
        run_participants(args.url, args.token, args.seconds, args.timeout, args.cafile)
    )
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    sys.exit(main())
