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
  valid code, and ``max_unauthenticated_per_address`` of them from one address. A new one
  beyond either takes the room of the oldest idle one (open ``IDLE_AFTER_S`` without a code,
  from the address holding the most; it is closed, 1008), so idle sockets held open never
  refuse a participant with a valid link; only when every one of them opened within
  ``IDLE_AFTER_S`` (a burst, or an address whose socket was just closed so, reopening it at
  once) is the new one refused (503) at the handshake, before viser builds a client (or the app
  a worker thread) for it. A page counts until its code is accepted (``admitted``). One
  without a valid code after ``max_unauthenticated_s`` is closed (1008; a page's viser client
  then reconnects on its own);
- a message larger than ``max_message_kb`` closes its connection (1009) as soon as its header
  arrives: nothing of it is read, so it cannot stall the event loop every page shares;
- a connection sending more than ``max_messages_per_s`` messages a second (over any 2 s) is
  closed (1008): each message costs viser's event loop, which every page's game shares;
- every frame is checked before viser reads it (``web/page_frames.py``: only the camera and
  GUI updates our pages send, every field checked); another is dropped and counted;
- a connection presenting ``max_token_tries`` wrong codes is closed (``wrong_code``), a second
  after the page was told why (its ``last_words``).
An episode in play when the gate closes its page for what it sent stops at once under that
reason (``on_close``; ``closed_as`` reads it back from the connection).

The monitor's port (``web/monitor.py``) has its own gate with the same limits, a page's key
counting as its code. Every refusal is counted in ``Gate.refused`` and logged with the peer,
never a code, through ``log_budget.py``: at most one line per kind and client a minute
(and five clients), the rest summarised, so a flood cannot flood the log.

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
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import viser
from websockets.asyncio.server import ServerConnection
from websockets.frames import CloseCode
from websockets.http11 import Request, Response

from study_server.log_budget import LogBudget
from study_server.serving.proxy import client_address, parse_trusted
from study_server.web import page_frames
from study_server.web.gate_rules import (
    Bucket,
    GateLimits,
    OriginPolicy,
    check_serve_address,
    exposure,
    is_loopback,
)
from study_server.web.viser_internals import live_connection, websockets_serve_wrapped, wrap_receive

log = logging.getLogger(__name__)

# Re-exported: the app, `serve` and the tests take the rules from the gate.
# A page presents its link's code within about a second of its handshake: one open this long
# without a valid code is idle, and the oldest idle one gives its room to a new page.
IDLE_AFTER_S = 3.0
# The close reasons the page's connection gets (``closed_as`` reads the first back).
FLOOD_REASON = "Too many messages."
TOKEN_TRIES_REASON = "Too many wrong participant codes."
# At the wrong-code limit, how long the page has to receive why before its connection closes.
LAST_WORDS_S = 1.0

__all__ = ["Gate", "GateLimits", "OriginPolicy", "check_serve_address", "exposure", "is_loopback"]


class Gate:
    """The server's door: the handshake hook (origin, connections per address, the cap on those
    without a valid code), the message size and rate limits, the check of every frame and the
    wrong-code limit; ``refused`` counts every refusal by kind, ``budget`` bounds their lines."""

    def __init__(self, limits: GateLimits, policy: OriginPolicy, name: str = "participant"):
        self.limits = limits
        self.policy = policy
        self.name = name  # which port's gate, in its log lines ("participant", "monitor")
        self.trusted = parse_trusted(limits.trusted_proxy)
        self.refused: Counter[str] = Counter()
        self.budget = LogBudget(log)
        self.port = 0  # the port served (set once viser listens)
        self._server: viser.ViserServer | None = None
        # Open without a valid code yet -> (its peer, when it opened); every open one -> peer.
        self._pending: dict[ServerConnection, tuple[str, float]] = {}
        self._peer_of: dict[ServerConnection, str] = {}
        self._evicted: dict[str, float] = {}  # address -> when one of its sockets was last closed
        self._by_client: dict[int, ServerConnection] = {}
        self._tries: Counter[int] = Counter()
        # Connection -> what to tell when the gate closes it for what it sent (``on_close``).
        self._close_hooks: dict[ServerConnection, Callable[[str], None]] = {}
        self._peers: dict[str, Bucket] = {}  # address -> its new-connection budget
        self._watching: set[asyncio.Task] = set()
        self._lock = threading.Lock()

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
            self._refuse("origin", peer, f"websocket from {peer} refused: origin {shown!r} is "
                         "not this server's address (serve --base-url)")  # fmt: skip
            return connection.respond(http.HTTPStatus.FORBIDDEN, "Origin not allowed.\n")
        if not self._may_connect(peer):
            self._refuse("rate", peer, f"websocket from {peer} refused: more than "
                         f"{self.limits.max_connects_per_min} a minute from this address "
                         "(serve --max-connects-per-min)")  # fmt: skip
            return connection.respond(http.HTTPStatus.TOO_MANY_REQUESTS, "Too many connections.\n")
        now = time.monotonic()
        with self._lock:
            victim, full = self._room(peer, now)
            if full is None:
                if victim is not None:
                    victim_peer, opened = self._pending.pop(victim)
                    self._evicted[victim_peer] = now
                    if len(self._evicted) > 10_000:
                        self._evicted = {a: t for a, t in self._evicted.items()
                                         if now - t < IDLE_AFTER_S}  # fmt: skip
                self._pending[connection] = (peer, now)
                self._peer_of[connection] = peer
        if full is not None:
            self._refuse("capacity", peer, f"websocket from {peer} refused: {full}")
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "Server busy.\n")
        if victim is not None:
            self._refuse("evicted", victim_peer, f"websocket from {victim_peer} closed: no valid "
                         f"code after {now - opened:.0f} s, and a new page needed its room "
                         "(serve --max-unauthenticated)")  # fmt: skip
            self._spawn(connection, victim.close(CloseCode.POLICY_VIOLATION, "Room needed."))
        self._spawn(connection, self._watch(connection, peer))
        wrap_receive(connection, lambda recv: self._metered(connection, peer, recv))
        return None

    def _room(self, peer: str, now: float) -> tuple[ServerConnection | None, str | None]:
        """Room for a new connection from ``peer``: (the idle one to close for it, or None; None,
        or why there is none). Under the lock. An address that just lost a socket so may not
        take another's room for IDLE_AFTER_S: a client reopening each socket as soon as it is
        closed would otherwise close its other idle ones in turn, and hold only young ones."""
        per_address = self.limits.max_unauthenticated_per_address
        may_evict = now - self._evicted.get(peer, -IDLE_AFTER_S) >= IDLE_AFTER_S
        if not is_loopback(peer):
            mine = [c for c, (p, _) in self._pending.items() if p == peer]
            if len(mine) >= per_address:
                victim = self._oldest_idle(mine, now) if may_evict else None
                if victim is None:
                    return None, (f"this address already holds {per_address} without a valid "
                                  "code (serve --max-unauthenticated-per-address)")  # fmt: skip
                return victim, None
        if len(self._pending) < self.limits.max_unauthenticated:
            return None, None
        # Full: the address holding the most gives up its oldest idle one first.
        holders = Counter(p for p, _ in self._pending.values()) if may_evict else Counter()
        for holder, _ in holders.most_common():
            victim = self._oldest_idle([c for c, (p, _) in self._pending.items() if p == holder],
                                       now)  # fmt: skip
            if victim is not None:
                return victim, None
        cap = self.limits.max_unauthenticated
        return None, (f"already {cap} opened in the last {IDLE_AFTER_S:g} s without a valid "
                      "code (serve --max-unauthenticated)")  # fmt: skip

    def _oldest_idle(self, connections: list[ServerConnection], now: float) -> Any:
        idle = [c for c in connections if now - self._pending[c][1] >= IDLE_AFTER_S]
        return min(idle, key=lambda c: self._pending[c][1]) if idle else None

    def _spawn(self, connection: ServerConnection, coro: Any) -> None:
        task = connection.loop.create_task(coro)
        self._watching.add(task)  # the loop keeps only a weak reference to a task
        task.add_done_callback(self._watching.discard)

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
        """``connection.recv`` with a token bucket (``max_messages_per_s``, 2 s of burst) that
        hands viser only the frames our pages send (``page_frames``: the rest are dropped)."""
        rate = float(self.limits.max_messages_per_s)
        bucket = Bucket(rate, 2 * rate)

        async def metered(*args: Any, **kwargs: Any) -> Any:
            while True:
                message = await recv(*args, **kwargs)
                if not bucket.take():
                    break
                why = page_frames.check(message)
                if why is None:
                    return message
                self._refuse("frame", peer, f"websocket from {peer}: a frame dropped unread "
                             f"({why})")  # fmt: skip
            self._refuse("flood", peer, f"websocket from {peer} closed: more than "
                         f"{rate:g} messages a second (serve --max-messages-per-s)")  # fmt: skip
            with self._lock:
                hook = self._close_hooks.get(connection)
            if hook is not None:  # now: a flooding page may take 10 s to answer the close
                hook("too_many_messages")
            await connection.close(CloseCode.POLICY_VIOLATION, FLOOD_REASON)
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
                self._refuse("idle", peer, f"websocket from {peer} closed: no valid code "
                             f"within {limit:g} s (serve --max-unauthenticated-s)")  # fmt: skip
                await connection.close(CloseCode.POLICY_VIOLATION, "No valid code in time.")
            await connection.wait_closed()
        with self._lock:
            self._pending.pop(connection, None)
            self._peer_of.pop(connection, None)
            self._close_hooks.pop(connection, None)
            for cid, conn in list(self._by_client.items()):
                if conn is connection:
                    del self._by_client[cid]
                    self._tries.pop(cid, None)
        sent = connection.protocol.close_sent
        if sent is not None and sent.code == CloseCode.MESSAGE_TOO_BIG:
            self._refuse("oversize", peer, f"websocket from {peer} closed: a message over "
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

    def peer(self, client_id: int) -> str:
        """The address of a client's connection ("?" once it is gone)."""
        conn = self._connection(client_id)
        with self._lock:
            return self._peer_of.get(conn, "?")  # type: ignore[arg-type]

    def note(self, kind: str, client_id: int, line: str) -> None:
        """A log line about a client that its own doing can repeat (counted: ``budget``)."""
        peer = self.peer(client_id)
        self.budget.note(kind, peer, f"{self.name} client {client_id} ({peer}): {line}")

    def on_close(self, conn: ServerConnection | None, hook: Callable[[str], None]) -> None:
        """Call ``hook(why)`` (on the event loop: it must be trivial) when the gate closes
        ``conn`` for what it sent, at that moment (``closed_as``'s words), not when its close
        handshake ends."""
        if conn is not None:
            with self._lock:
                self._close_hooks[conn] = hook

    def admitted(self, client_id: int) -> None:
        """The client presented a valid code: it no longer counts against the cap."""
        conn = self._connection(client_id)
        with self._lock:
            self._pending.pop(conn, None)  # type: ignore[arg-type]

    def wrong_code(
        self,
        client_id: int,
        what: str = "a wrong code",
        last_words: Callable[[], None] | None = None,
    ) -> bool:
        """The client presented a wrong code (``what`` says how, never the code); True when that
        was its last try (it is closed). ``last_words``: called first at the limit, so that the
        page says why (its connection is closed ``LAST_WORDS_S`` later, once that has gone)."""
        with self._lock:
            self._tries[client_id] += 1
            tries = self._tries[client_id]
        self.note("wrong_code", client_id, what)
        if tries < self.limits.max_token_tries:
            return False
        conn = self._connection(client_id)
        if tries == self.limits.max_token_tries:
            peer = self.peer(client_id)
            self._refuse("token_tries", peer, f"{self.name} client {client_id} ({peer}) closed: "
                         f"{tries} wrong participant codes (serve --max-token-tries)")  # fmt: skip
        if tries == self.limits.max_token_tries and last_words is not None:
            last_words()
        if conn is not None:
            asyncio.run_coroutine_threadsafe(_close_after(conn, TOKEN_TRIES_REASON), conn.loop)
        return True

    def _refuse(self, kind: str, peer: str, line: str) -> None:
        with self._lock:
            self.refused[kind] += 1
        self.budget.note(kind, peer, f"{self.name} port: {line}")


async def _close_after(conn: ServerConnection, reason: str) -> None:
    await asyncio.sleep(LAST_WORDS_S)
    await conn.close(CloseCode.POLICY_VIOLATION, reason)


def closed_as(conn: ServerConnection | None) -> str | None:
    """Why the gate closed ``conn``: "too_many_messages" (``max_messages_per_s``),
    "message_too_big" (``max_message_kb``), or None (it did not, or not yet)."""
    sent = conn.protocol.close_sent if conn is not None else None
    if sent is None:
        return None
    if sent.code == CloseCode.MESSAGE_TOO_BIG:
        return "message_too_big"
    if sent.code == CloseCode.POLICY_VIOLATION and sent.reason == FLOOD_REASON:
        return "too_many_messages"
    return None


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
