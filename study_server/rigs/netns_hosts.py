"""Hosts made on this machine for the tests and the ``hosts`` bench: network namespaces, each
with an address of its own.

``network_hosts(n)`` makes ``n`` namespaces, each joined to this (the root) namespace by a veth
pair: host ``i`` is ``169.254.<net>.<4i+2>`` inside, and this side of its pair is
``169.254.<net>.<4i+1>`` (a /30 each). 169.254.0.0/16 is link-local: never routed off a link,
so nothing sent to these addresses can leave the machine, and the addresses exist only inside
the pairs made here (``<net>`` comes from the test process's pid, so two runs at once do not
meet). Each host has its own loopback too. A server started with ``Host.popen`` runs inside its
namespace; its address is reachable from this namespace (where nginx and the browser run) and
from nowhere else. Everything is deleted on exit, passed or failed.

Making namespaces needs CAP_SYS_ADMIN and CAP_NET_ADMIN (root, as ``make test`` runs in CI);
``netns_missing()`` says why not where they cannot be made, and the tests skip with it (the
bench section says so and measures nothing).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

IP = shutil.which("ip") or "/usr/sbin/ip"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run([IP, *args], capture_output=True, text=True, timeout=30, check=check)


def _tag() -> str:
    return f"ss{os.getpid() % 100000}"


def _subnet() -> int:
    """The third byte of this process's 169.254.x.0/24: distinct for each of up to five parallel
    test workers (pytest-xdist's PYTEST_XDIST_WORKER=gw<n>), which share the root namespace."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw")
    return 16 + 40 * (int(worker) % 5 if worker.isdigit() else 0) + os.getpid() % 40


def netns_missing() -> str | None:
    """Why test hosts cannot be made here, or None (a throw-away namespace is tried)."""
    if not os.path.exists(IP):
        return "the ip command is not installed (apt-get install iproute2)"
    probe = f"{_tag()}probe"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"`ip netns add` is not permitted here: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


@dataclass(frozen=True)
class Host:
    """One test host: its namespace, its address, and this namespace's address towards it."""

    netns: str
    address: str
    gateway: str

    def popen(self, argv: list[str], **kwargs: Any) -> subprocess.Popen:
        """``argv`` run inside the host's namespace."""
        return subprocess.Popen([IP, "netns", "exec", self.netns, *argv], **kwargs)

    def run(self, argv: list[str], **kwargs: Any) -> subprocess.CompletedProcess:
        kwargs.setdefault("timeout", 30)
        return subprocess.run([IP, "netns", "exec", self.netns, *argv], **kwargs)


@contextlib.contextmanager
def network_hosts(n: int) -> Iterator[list[Host]]:
    """``n`` hosts (n <= 60), deleted on exit with every link they had."""
    tag, net = _tag(), _subnet()
    made: list[str] = []
    hosts = []
    try:
        for i in range(n):
            name, outer, inner = f"{tag}h{i}", f"{tag}o{i}", f"{tag}i{i}"
            gateway, address = f"169.254.{net}.{4 * i + 1}", f"169.254.{net}.{4 * i + 2}"
            _ip("netns", "add", name)
            made.append(name)
            _ip("link", "add", outer, "type", "veth", "peer", "name", inner)
            _ip("link", "set", inner, "netns", name)
            _ip("addr", "add", f"{gateway}/30", "dev", outer)
            _ip("link", "set", outer, "up")
            for args in (
                ("addr", "add", f"{address}/30", "dev", inner),
                ("link", "set", inner, "up"),
                ("link", "set", "lo", "up"),
            ):
                _ip("-n", name, *args)
            hosts.append(Host(name, address, gateway))
        yield hosts
    finally:
        for i, name in enumerate(made):
            # A server the test left running in it (it failed mid-way): only this namespace's.
            pids = _ip("netns", "pids", name, check=False).stdout.split()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            # Deleting the namespace deletes the inner end, and with it the pair.
            _ip("netns", "del", name, check=False)
            _ip("link", "del", f"{tag}o{i}", check=False)
