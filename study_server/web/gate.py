"""Who may connect to the study server, and how much they may send.

viser serves the page and its websocket with the `websockets` library. The gate sits in that
server's opening handshake (websockets' ``process_request``) and in its message limit
(``max_size``):

- a websocket whose ``Origin`` is not the study's address is refused (403): a page of another
  site must not drive a participant's session from their browser. The study's address is
  ``serve --base-url`` and this machine's own names (localhost, 127.0.0.1, [::1]) at the port
  served; a specific ``--host`` address counts too. A handshake without an ``Origin`` comes from
  no browser (a script can forge any value), so it is let through;
- one address may open at most ``max_connects_per_min`` websockets a minute (429 beyond);
- at most ``max_unauthenticated`` websockets may be open at once without having presented a
  valid participant code, and ``max_unauthenticated_per_address`` of them from one address; a
  new one beyond either is refused (503) at the handshake, before viser builds a client (or the
  app a worker thread) for it. A page counts until its code is accepted (``admitted``), so a
  participant typing their code counts too. One without a valid code after
  ``max_unauthenticated_s`` is closed (1008; a page's viser client then reconnects on its own),
  so idle sockets held open cannot keep every participant out for longer than that;
- a message larger than ``max_message_kb`` closes its connection (1009) as soon as its header
  arrives: nothing of it is read, so it cannot stall the event loop every page shares;
- a connection sending more than ``max_messages_per_s`` messages a second (over any 2 s) is
  closed (1008): each message costs viser's event loop, which every page's game shares;
- a connection presenting ``max_token_tries`` wrong codes is closed (``wrong_code``).

Every refusal is one log line (the peer, never a code) and counted in ``Gate.refused``; a flood
of one kind is logged at most once a second, with the number left out.

viser takes neither a handshake hook nor a message limit from its caller: ``Gate.installed``
gives them to the server ``ViserServer()`` starts, the message rate is metered by the
connection's ``recv``, replaced at the handshake, and a connection is closed from the app through
its raw connection; each of these is a function of ``web/viser_internals.py``, which says which
internal of the pinned viser it relies on.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import ipaddress
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

import viser
from websockets.asyncio.server import ServerConnection
from websockets.frames import CloseCode
from websockets.http11 import Request, Response

from study_server.serving.proxy import client_address, parse_trusted
from study_server.web.viser_internals import live_connection, websockets_serve_wrapped, wrap_receive

log = logging.getLogger(__name__)

LOCAL_NAMES = ("localhost", "127.0.0.1", "::1")
WILDCARD_HOSTS = ("0.0.0.0", "::", "")
DEFAULT_PORTS = {"http": 80, "https": 443, "ws": 80, "wss": 443}
LOG_EVERY_S = 1.0  # at most one refusal line per kind and second (the rest are counted)


@dataclass(frozen=True)
class GateLimits:
    """What a browser connection may do before it is refused or closed (`serve` settings)."""

    max_message_kb: int = 64
    """Largest websocket message a page may send, in KiB; a larger one closes its connection at
    once, unread (the page's largest, its hello, is under 1 KiB; viser's own limit is 50 MiB)."""
    max_unauthenticated: int = 32
    """Websockets open at once without a valid participant code (a page counts until its code is
    accepted); beyond it a new one is refused at the handshake, before anything is built for it."""
    max_unauthenticated_per_address: int = 8
    """Of those, how many one address may hold (behind the TLS proxy: its X-Forwarded-For; this
    machine's own pages are not limited), so one client cannot take them all; a lab room behind
    one NAT holds a page in this state only until its link's code arrives, milliseconds."""
    max_unauthenticated_s: float = 120.0
    """Seconds a websocket may stay open without a valid participant code; then it is closed (the
    page's viser client reconnects by itself, so a participant typing a code just gets a fresh
    connection). Without it, idle sockets held at the cap would lock every participant out."""
    max_token_tries: int = 10
    """Wrong participant codes (in the link or typed) one connection may present; then it is
    closed (a reload opens a new one, which counts against max_unauthenticated meanwhile)."""
    max_messages_per_s: int = 100
    """Websocket messages a page may send per second, over any 2 s; beyond it the connection is
    closed. A page sends a few (a key change, a report a second, two pongs a second in play);
    each costs the event loop every page shares, so a flood would slow the others' games."""

    max_connects_per_min: int = 20
    """New websockets one address may open per minute, as many at once; beyond it a new one is
    refused at the handshake. A page opens one per load or reconnect (behind the TLS proxy the
    address is its X-Forwarded-For; this machine's own pages are not limited); each costs the
    event loop a new client's setup."""

    trusted_proxy: tuple[str, ...] = ()
    """Proxies whose X-Forwarded-For is believed (addresses or CIDRs: the front's, when nginx
    runs on another machine; serving/proxy.py), so the limits above count each participant's
    own address; this machine's loopback is always trusted. From anyone else the header is
    ignored."""

    def __post_init__(self) -> None:
        for name in ("max_message_kb", "max_unauthenticated", "max_unauthenticated_per_address",
                     "max_token_tries", "max_messages_per_s", "max_connects_per_min",
                     "max_unauthenticated_s"):  # fmt: skip
            value = getattr(self, name)
            if not value >= 1 or value == float("inf"):  # NaN fails too
                raise ValueError(f"--{name.replace('_', '-')} must be a finite number >= 1")
        parse_trusted(self.trusted_proxy)  # ValueError naming a bad one


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def exposure(host: str, base_url: str | None) -> str | None:
    """The one warning ``serve`` prints at start, or None: serving beyond this machine without
    TLS in front (a base URL starting with https:// says a TLS proxy is in front)."""
    if is_loopback(host) or (base_url or "").lower().startswith("https://"):
        return None
    return (
        f"warning: serving on {host or 'every interface'} beyond this machine over plain http "
        "and ws://: anyone on the network can read the traffic, participant codes included; "
        "on anything but a closed lab network put TLS in front (docs/deployment.md) and give "
        "--base-url https://..."
    )


def check_serve_address(host: str, base_url: str | None) -> None:
    """ValueError for a start the gate cannot serve: every interface without --base-url would
    refuse every other machine's page (their origin is an address we cannot know)."""
    if host in WILDCARD_HOSTS and not base_url:
        raise ValueError(
            f"--host {host or '(every interface)'} needs --base-url, the address participants "
            "open (as in `participant new --base-url`): a page's origin is checked against it"
        )
    if base_url is not None:
        parts = urlsplit(base_url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"--base-url {base_url!r}: not an http:// or https:// address")


def _origin(url: str) -> tuple[str, str, int] | None:
    try:
        parts = urlsplit(url.strip())
        scheme, name, port = parts.scheme.lower(), (parts.hostname or "").lower(), parts.port
    except ValueError:  # a port that is not a number
        return None
    if scheme not in DEFAULT_PORTS or not name:
        return None
    return scheme, name, port if port is not None else DEFAULT_PORTS[scheme]


class OriginPolicy:
    """The origins whose pages may open a websocket (see the module docstring)."""

    def __init__(self, host: str, base_url: str | None):
        self.base = _origin(base_url) if base_url else None
        self.host = host.strip("[]").lower()

    def allows(self, origin: str | None, port: int) -> bool:
        if origin is None:  # no browser sends none; a script can send any (see module doc)
            return True
        got = _origin(origin)
        if got is None:
            return False
        scheme, name, got_port = got
        if self.base is not None and got == self.base:
            return True
        names = LOCAL_NAMES if self.host in WILDCARD_HOSTS else (*LOCAL_NAMES, self.host)
        return scheme in ("http", "https") and name in names and got_port == port


class Bucket:
    """A token bucket: ``rate`` takes a second on average, ``burst`` at once."""

    def __init__(self, rate: float, burst: float):
        self.rate, self.burst = rate, burst
        self.tokens, self.at = burst, time.monotonic()

    def take(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate)
        self.at = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True

    def idle(self) -> bool:
        """Full again: it can be forgotten (a new one is the same)."""
        return self.tokens + (time.monotonic() - self.at) * self.rate >= self.burst


class Gate:
    """The server's door: the handshake hook (origin, connections per address, the cap on those
    without a valid code), the message size and rate limits and the wrong-code limit;
    ``refused`` counts every refusal by kind."""

    def __init__(self, limits: GateLimits, policy: OriginPolicy):
        self.limits = limits
        self.policy = policy
        self.trusted = parse_trusted(limits.trusted_proxy)
        self.refused: Counter[str] = Counter()
        self.port = 0  # the port served (set once viser listens)
        self._server: viser.ViserServer | None = None
        self._pending: dict[ServerConnection, str] = {}  # open, no valid code yet -> its peer
        self._by_client: dict[int, ServerConnection] = {}
        self._tries: Counter[int] = Counter()
        self._peers: dict[str, Bucket] = {}  # address -> its new-connection budget
        self._watching: set[asyncio.Task] = set()
        self._lock = threading.Lock()
        self._logged: dict[str, tuple[float, int]] = {}  # kind -> (last line, left out since)

    @property
    def max_bytes(self) -> int:
        return self.limits.max_message_kb * 1024

    # ---- installing the hook (see the module docstring) ----
    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        """Wrap the body (``viser.ViserServer(...)``): its websockets server gets the gate."""

        def adjust(kwargs: dict[str, Any]) -> None:
            kwargs["max_size"] = self.max_bytes
            kwargs["process_request"] = self._process_request(kwargs.get("process_request"))

        with websockets_serve_wrapped(adjust):
            yield

    def bind(self, server: viser.ViserServer) -> None:
        self._server = server
        self.port = server.get_port()

    # ---- the handshake (viser's event loop) ----
    def _process_request(self, inner: Callable | None) -> Callable:
        def process_request(connection: ServerConnection, request: Request) -> Response | None:
            if request.headers.get("Upgrade", "").lower() == "websocket":
                refusal = self._admit(connection, request)
                if refusal is not None:
                    return refusal
            return inner(connection, request) if inner is not None else None

        return process_request

    def _admit(self, connection: ServerConnection, request: Request) -> Response | None:
        peer = _peer(connection, request, self.trusted)
        origin = request.headers.get("Origin")
        if not self.policy.allows(origin, self.port):
            shown = origin if origin is None or len(origin) <= 100 else origin[:100] + "..."
            self._refuse("origin", f"websocket from {peer} refused: origin {shown!r} is not "
                         "the study's address (serve --base-url)")  # fmt: skip
            return connection.respond(http.HTTPStatus.FORBIDDEN, "Origin not allowed.\n")
        if not self._may_connect(peer):
            self._refuse("rate", f"websocket from {peer} refused: more than "
                         f"{self.limits.max_connects_per_min} a minute from this address "
                         "(serve --max-connects-per-min)")  # fmt: skip
            return connection.respond(http.HTTPStatus.TOO_MANY_REQUESTS, "Too many connections.\n")
        per_address = self.limits.max_unauthenticated_per_address
        with self._lock:
            full = len(self._pending) >= self.limits.max_unauthenticated
            mine = not is_loopback(peer) and (
                sum(p == peer for p in self._pending.values()) >= per_address
            )
            if not (full or mine):
                self._pending[connection] = peer
        if full or mine:
            if full:
                why = (f"already {self.limits.max_unauthenticated} open without a valid "
                       "participant code (serve --max-unauthenticated)")  # fmt: skip
            else:
                why = (f"this address already holds {per_address} without a valid participant "
                       "code (serve --max-unauthenticated-per-address)")  # fmt: skip
            self._refuse("capacity", f"websocket from {peer} refused: {why}")
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "Server busy.\n")
        task = connection.loop.create_task(self._watch(connection, peer))
        self._watching.add(task)  # the loop keeps only a weak reference to a task
        task.add_done_callback(self._watching.discard)
        wrap_receive(connection, lambda recv: self._metered(connection, peer, recv))
        return None

    def _may_connect(self, peer: str) -> bool:
        if is_loopback(peer):  # this machine's own browser (a proxy's clients come with XFF)
            return True
        per_min = self.limits.max_connects_per_min
        with self._lock:
            if len(self._peers) > 10_000:  # many addresses: forget those that are quiet again
                self._peers = {k: b for k, b in self._peers.items() if not b.idle()}
            bucket = self._peers.setdefault(peer, Bucket(per_min / 60.0, per_min))
            return bucket.take()

    def _metered(self, connection: ServerConnection, peer: str, recv: Callable) -> Callable:
        """``connection.recv`` with a token bucket: ``max_messages_per_s``, 2 s of burst."""
        rate = float(self.limits.max_messages_per_s)
        bucket = Bucket(rate, 2 * rate)

        async def metered(*args: Any, **kwargs: Any) -> Any:
            message = await recv(*args, **kwargs)
            if bucket.take():
                return message
            self._refuse("flood", f"websocket from {peer} closed: more than "
                         f"{rate:g} messages a second (serve --max-messages-per-s)")  # fmt: skip
            await connection.close(CloseCode.POLICY_VIOLATION, "Too many messages.")
            while True:  # what arrived before the close goes unread until recv raises
                await recv(*args, **kwargs)  # ConnectionClosed, which viser lets go

        return metered

    async def _watch(self, connection: ServerConnection, peer: str) -> None:
        """Close it if it has no valid code after ``max_unauthenticated_s``; forget it when it
        closes; say so when it sent too big a message."""
        limit = self.limits.max_unauthenticated_s
        try:
            await asyncio.wait_for(connection.wait_closed(), limit)
        except TimeoutError:
            with self._lock:
                idle = connection in self._pending
            if idle:
                self._refuse("idle", f"websocket from {peer} closed: no valid participant code "
                             f"within {limit:g} s (serve --max-unauthenticated-s)")  # fmt: skip
                await connection.close(CloseCode.POLICY_VIOLATION, "No participant code in time.")
            await connection.wait_closed()
        with self._lock:
            self._pending.pop(connection, None)
            for cid, conn in list(self._by_client.items()):
                if conn is connection:
                    del self._by_client[cid]
                    self._tries.pop(cid, None)
        sent = connection.protocol.close_sent
        if sent is not None and sent.code == CloseCode.MESSAGE_TOO_BIG:
            self._refuse("oversize", f"websocket from {peer} closed: a message over "
                         f"{self.limits.max_message_kb} KiB (serve --max-message-kb)")  # fmt: skip

    # ---- what the app tells us (any thread) ----
    def _connection(self, client_id: int) -> ServerConnection | None:
        with self._lock:
            conn = self._by_client.get(client_id)
        if conn is None and self._server is not None:
            conn = live_connection(self._server, client_id)
            if conn is not None:
                with self._lock:
                    self._by_client[client_id] = conn
        return conn

    def admitted(self, client_id: int) -> None:
        """The client presented a valid participant code: it no longer counts against the cap."""
        conn = self._connection(client_id)
        with self._lock:
            self._pending.pop(conn, None)  # type: ignore[arg-type]

    def wrong_code(self, client_id: int) -> bool:
        """The client presented a wrong code; True when that was its last try (it is closed)."""
        with self._lock:
            self._tries[client_id] += 1
            tries = self._tries[client_id]
        if tries < self.limits.max_token_tries:
            return False
        conn = self._connection(client_id)
        if tries == self.limits.max_token_tries:
            self._refuse("token_tries", f"client {client_id} closed: {tries} wrong participant "
                         "codes (serve --max-token-tries)")  # fmt: skip
        if conn is not None:
            reason = "Too many wrong participant codes."
            asyncio.run_coroutine_threadsafe(
                conn.close(CloseCode.POLICY_VIOLATION, reason), conn.loop
            )
        return True

    def _refuse(self, kind: str, line: str) -> None:
        with self._lock:
            self.refused[kind] += 1
            last, left_out = self._logged.get(kind, (0.0, 0))
            now = time.monotonic()
            if now - last < LOG_EVERY_S:
                self._logged[kind] = (last, left_out + 1)
                return
            self._logged[kind] = (now, 0)
        more = f" ({left_out} more like it not logged)" if left_out else ""
        log.warning("%s%s", line, more)


class _NoRejectionLines(logging.Filter):
    """websockets logs each refused handshake itself; the gate's own line says why."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("connection rejected")


logging.getLogger("websockets.server").addFilter(_NoRejectionLines())


def _peer(connection: ServerConnection, request: Request, trusted: tuple = ()) -> str:
    """Who knocked: the socket's peer, or the client a trusted proxy forwarded for (the TLS
    proxy in front: docs/deployment.md; serving/proxy.py reads X-Forwarded-For)."""
    address = connection.remote_address
    peer = str(address[0]) if address else "?"
    return client_address(peer, request.headers.get("X-Forwarded-For"), trusted)
