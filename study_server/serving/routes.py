"""The one definition of where each serving process is reached: its path prefix and address.

A study is served by hosts (machines; ``serve --host-id``), each running ``serve --workers N``:
N serving processes on the ports after ``--port``. Process ``n`` (1-based) of host ``a`` is
reached through the front at ``/s/a<n>/``; nginx strips the prefix on the way in, so the process
serves its page at ``/`` as ever. The prefix is a path, not a query parameter: viser's page opens
its websocket at its own address without the query string (``wss://<host>/s/a1``, no trailing
slash), which must reach the same process as the page did.
"""

from __future__ import annotations

import re
import urllib.parse
from dataclasses import dataclass

PREFIX = "/s/"  # every serving process's path starts here
HOST_ID_RE = re.compile(r"^[a-z]$")  # its participant numbers follow from it (shard.py)
DEFAULT_HOST_ID = "a"


def check_host_id(host_id: str) -> str:
    """The id, or ValueError with the one-line reason."""
    if not HOST_ID_RE.match(host_id):
        raise ValueError(f"--host-id {host_id!r}: one lower-case letter (a, b, ...)")
    return host_id


def process_name(host_id: str, index: int) -> str:
    """``a1`` for the first process (``index`` 0) of host ``a``."""
    return f"{host_id}{index + 1}"


def process_prefix(host_id: str, index: int) -> str:
    """The path, with its slashes, nginx routes to that process: ``/s/a1/``."""
    return f"{PREFIX}{process_name(host_id, index)}/"


def process_url(base_url: str, host_id: str, index: int, query: str) -> str:
    """A participant's page on that process, through the front at ``base_url``."""
    parts = urllib.parse.urlsplit(base_url)
    path = parts.path.rstrip("/") + process_prefix(host_id, index)
    return urllib.parse.urlunsplit((parts.scheme, parts.netloc, path, query, ""))


@dataclass(frozen=True)
class Process:
    """One serving process as the front sees it."""

    name: str  # a1
    address: str  # host:port it listens on

    @property
    def prefix(self) -> str:
        return f"{PREFIX}{self.name}/"


def parse_host(spec: str) -> tuple[str, str]:
    """``a=10.0.0.2`` -> (``a``, ``10.0.0.2``); ValueError with the reason."""
    name, sep, address = spec.partition("=")
    if not sep or not address.strip():
        raise ValueError(f"--hosts {spec!r}: give NAME=ADDRESS, e.g. a=10.0.0.2")
    check_host_id(name.strip())
    return name.strip(), address.strip()


def netloc(address: str, port: int) -> str:
    """``host:port``, an IPv6 address in brackets."""
    address = address.strip("[]")
    return f"[{address}]:{port}" if ":" in address else f"{address}:{port}"


def processes(
    hosts: list[tuple[str, str]], workers: int, port: int, several: bool = False
) -> list[Process]:
    """Every serving process of ``hosts`` (name, address), each running ``serve --port port
    --workers workers``: one process at ``port`` itself (a single machine's ``--workers 1``),
    else ``workers`` at the ports after it; ``several``: hosts of a study served from several
    machines (``--host-id``), whose entry is always at ``port``."""
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    out = []
    for host_id, address in hosts:
        if workers == 1 and not several:
            out.append(Process(process_name(host_id, 0), netloc(address, port)))
        else:
            out += [
                Process(process_name(host_id, i), netloc(address, port + 1 + i))
                for i in range(workers)
            ]
    names = [p.name for p in out]
    if len(set(names)) != len(names):
        raise ValueError("--hosts: every host needs a name of its own")
    return out


def host_entries(hosts: list[tuple[str, str]], port: int) -> list[Process]:
    """Each host's entry (``serve --host-id``'s ``--port``), reached at ``/s/<host>/``: a
    participant's own link made on that host (``participant new --base-url .../s/b/``)."""
    return [Process(host_id, netloc(address, port)) for host_id, address in hosts]


def host_ports(specs: list[str], port: str) -> list[tuple[str, str]]:
    """``--hosts NAME=ADDRESS:PORT ...`` as (name, address) pairs, each address with its port
    (``port`` names which, for the message); SystemExit with the one-line reason otherwise."""
    pairs = []
    for spec in specs:
        try:
            name, address = parse_host(spec)
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
        if ":" not in address.rsplit("]", 1)[-1]:
            raise SystemExit(f"error: --hosts {spec!r}: give NAME=ADDRESS:{port}")
        pairs.append((name, address))
    return pairs
