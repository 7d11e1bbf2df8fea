"""serving/proxy.py: X-Forwarded-For believed only from trusted proxies (serve --trusted-proxy)."""

from __future__ import annotations

from pathlib import Path

import pytest

from study_server.serving.proxy import client_address, parse_trusted
from study_server.web.gate import GateLimits
from study_server.web.workers import child_args

FRONT = parse_trusted(["169.254.7.1", "10.1.0.0/16"])


def test_the_header_is_believed_only_from_a_trusted_peer():
    # The front on another machine: its participants' own addresses.
    assert client_address("169.254.7.1", "203.0.113.9", FRONT) == "203.0.113.9"
    assert client_address("10.1.4.4", "198.51.100.2", FRONT) == "198.51.100.2"
    # Anyone else's header is their word only: the socket's peer counts.
    assert client_address("203.0.113.50", "127.0.0.1", FRONT) == "203.0.113.50"
    assert client_address("169.254.7.2", "203.0.113.9", FRONT) == "169.254.7.2"
    # Without --trusted-proxy, as before: only this machine's own nginx (loopback).
    assert client_address("169.254.7.1", "203.0.113.9") == "169.254.7.1"
    assert client_address("127.0.0.1", "203.0.113.9") == "203.0.113.9"
    assert client_address("169.254.7.1", None, FRONT) == "169.254.7.1"


def test_a_forged_left_part_is_not_believed():
    """A browser can send its own X-Forwarded-For; nginx appends what it saw. Read from the
    right, past our own proxies only."""
    forged = "127.0.0.1, 203.0.113.9"  # "127.0.0.1" typed by the client, to look local
    assert client_address("169.254.7.1", forged, FRONT) == "203.0.113.9"
    # Two of our proxies in a row (a local nginx behind the front): the client before them.
    assert client_address("127.0.0.1", "198.51.100.7, 10.1.0.3", FRONT) == "198.51.100.7"
    assert client_address("169.254.7.1", " , ", FRONT) == "169.254.7.1"


def test_bad_trusted_proxies_are_refused_with_the_reason():
    with pytest.raises(ValueError, match="not an address or CIDR"):
        parse_trusted(["10.0.0.0/33"])
    with pytest.raises(ValueError, match="--trusted-proxy 'front'"):
        GateLimits(trusted_proxy=("front",))
    assert parse_trusted(["fd00::/64"])[0].prefixlen == 64


def test_workers_get_the_trusted_proxies_too():
    from study_server.web.serve import ServeConfig

    cfg = ServeConfig(data=Path("d"), workers=2,
                      limits=GateLimits(trusted_proxy=("10.0.0.1", "10.2.0.0/16")))  # fmt: skip
    args = child_args(cfg, 8081)
    i = args.index("--trusted-proxy")
    assert args[i + 1 : i + 3] == ["10.0.0.1", "10.2.0.0/16"]
    assert "--trusted-proxy" not in child_args(ServeConfig(data=Path("d"), workers=2), 8081)
