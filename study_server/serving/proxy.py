"""Whose address a request is: the socket's peer, or what a trusted proxy says it forwarded.

nginx appends the address it saw to ``X-Forwarded-For`` (``$proxy_add_x_forwarded_for``); a
browser can put anything before it. So the header is read from the right, and only as far as
the addresses in it are proxies we were told to trust (``serve --trusted-proxy``; this
machine's own loopback always, where the single-machine recipe's nginx runs): the first address
that is not one is the client. From any other peer the header is anyone's word and is ignored.
Behind a front on another machine every participant would otherwise share the front's address,
and the gate's per-address limits would refuse a launch.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable

Network = ipaddress.IPv4Network | ipaddress.IPv6Network


def parse_trusted(specs: Iterable[str]) -> tuple[Network, ...]:
    """Addresses or CIDRs (``10.0.0.1``, ``10.0.0.0/24``, ``fd00::/64``); ValueError naming the
    one that is neither."""
    out = []
    for spec in specs:
        try:
            out.append(ipaddress.ip_network(spec.strip(), strict=False))
        except ValueError:
            raise ValueError(
                f"--trusted-proxy {spec!r}: not an address or CIDR (e.g. 10.0.0.1, 10.0.0.0/24)"
            ) from None
    return tuple(out)


def _trusted(address: str, trusted: tuple[Network, ...]) -> bool:
    try:
        ip = ipaddress.ip_address(address.strip().strip("[]"))
    except ValueError:
        return False
    return ip.is_loopback or any(ip in net for net in trusted)


def client_address(peer: str, forwarded: str | None, trusted: tuple[Network, ...] = ()) -> str:
    """The client's address (at most 64 characters) for a request from ``peer`` carrying
    ``forwarded`` (its X-Forwarded-For, or None)."""
    if not forwarded or not _trusted(peer, trusted):
        return peer
    hops = [h.strip() for h in forwarded.split(",") if h.strip()]
    for hop in reversed(hops):
        if not _trusted(hop, trusted):
            return hop[:64]
    return (hops[0] if hops else peer)[:64]  # a chain of our own proxies: the first of them
