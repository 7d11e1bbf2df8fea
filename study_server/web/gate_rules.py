"""The gate's rules as data: its limits (``GateLimits``, `serve` settings), the origins whose pages
may connect (``OriginPolicy``), the address checks ``serve`` makes at start, and the token bucket
the rate limits use. ``web/gate.py`` enforces them.
"""

from __future__ import annotations

import ipaddress
import time
from dataclasses import dataclass
from urllib.parse import urlsplit

from study_server.serving.proxy import parse_trusted

LOCAL_NAMES = ("localhost", "127.0.0.1", "::1")
WILDCARD_HOSTS = ("0.0.0.0", "::", "")
DEFAULT_PORTS = {"http": 80, "https": 443, "ws": 80, "wss": 443}


@dataclass(frozen=True)
class GateLimits:
    """What a browser connection may do before it is refused or closed (`serve` settings)."""

    max_message_kb: int = 64
    """Largest websocket message a page may send, in KiB; a larger one closes its connection at
    once, unread (the page's largest, its hello, is under 1 KiB; viser's own limit is 50 MiB)."""
    max_unauthenticated: int = 32
    """Websockets open at once without a valid participant code (a page counts until its code is
    accepted); a new one beyond closes the oldest idle one (3 s without a code, from the address
    holding the most), and only a burst of new ones is refused at the handshake, before anything
    is built for it. The monitor's port has its own (a page counts until its key matched)."""
    max_unauthenticated_per_address: int = 8
    """Of those, how many one address may hold (behind the TLS proxy: its X-Forwarded-For; this
    machine's own pages are not limited), so one client cannot take them all; a new one beyond
    closes that address's oldest idle one. A lab room behind one NAT holds a page in this state
    only until its link's code arrives, about a second."""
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
