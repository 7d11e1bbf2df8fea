"""Several hosts behind one https address, for real: network namespaces as the hosts.

Each test host (tests/netns_hosts.py) is a network namespace with an address of its own and its
own `study-server serve` on its own data folder; Debian's nginx, in this namespace, holds the
TLS certificate (made with ``openssl`` here) and routes by path prefix with the configuration
``study-server deploy-nginx`` writes; headless Chromium opens the pages through it. Traffic goes
only to loopback and to these namespaces' link-local addresses.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from netns_hosts import Host, netns_missing, network_hosts
from test_deploy import (
    SMOKE,
    free_port,
    listening,
    nginx_missing,
    running_nginx,
    self_signed_certificate,
    site,
)

from study_server.bench.browser import click, smoke_protocol, wait_for
from study_server.server.storage import ParticipantStore

_why_not = nginx_missing() or netns_missing()
pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(_why_not is not None, reason=str(_why_not)),
]


@contextlib.contextmanager
def serve_on(host: Host, data: Path, port: int, public: str, *extra: str) -> Iterator[Path]:
    """`serve` inside ``host``'s namespace on its address; yields its log file."""
    log = data.parent / f"serve-{host.netns}.log"
    argv = [sys.executable, "-m", "study_server.cli", "serve", "--protocol", str(SMOKE),
            "--data", str(data), "--host", host.address, "--port", str(port),
            "--base-url", public, *extra]  # fmt: skip
    with open(log, "wb") as out:
        proc = host.popen(argv, stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_for(
            lambda: proc.poll() is not None or listening(port, host.address),
            180,
            f"serve on {host.address}",
        )
        assert proc.poll() is None, log.read_text()
        yield log
    finally:
        proc.terminate()  # SIGTERM: its sessions are closed as a service manager's stop does
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def front_site(tmp_path: Path, hosts: list[Host], port: int, entry: str) -> tuple[str, str, int]:
    """What `deploy-nginx` writes for ``hosts`` (a, b, ...; one process each, at ``port``),
    with a test certificate: (configuration, public URL, https port)."""
    https, plain = free_port(), free_port()
    cert, key = self_signed_certificate(tmp_path)
    names = tuple(f"{chr(ord('a') + i)}={h.address}" for i, h in enumerate(hosts))
    conf = site(tmp_path, https, plain, cert, key, entry=entry, hosts=names, port=port)
    return conf, f"https://127.0.0.1:{https}", https


def test_each_hosts_process_is_reached_by_its_path_prefix(new_page, tmp_path):
    """Two hosts, a page on each through the front: /s/a1/ reaches host a's server and its
    websocket, /s/b1/ host b's (each participant lives in their own host's data folder)."""
    protocol = smoke_protocol()
    port = free_port()
    with network_hosts(2) as hosts:
        site, public, https = front_site(tmp_path, hosts, port, f"{hosts[0].address}:{port}")
        stores, tokens = [], []
        for name in "ab":
            store = ParticipantStore(tmp_path / f"data-{name}")
            stores.append(store)
            tokens.append(store.create(protocol))
        with (
            serve_on(hosts[0], tmp_path / "data-a", port, public),
            serve_on(hosts[1], tmp_path / "data-b", port, public),
            running_nginx(tmp_path, site, (https,)),
        ):
            for prefix, store, (record, token) in zip(("a1", "b1"), stores, tokens, strict=True):
                page = new_page(ignore_https_errors=True)  # the test's own certificate
                page.goto(f"{public}/s/{prefix}/?p={token}")
                page.get_by_role("button", name="I agree").wait_for(timeout=120_000)
                click(page, "I agree")
                wait_for(lambda s=store, r=record: s.status(r.id) == "instructions", 30,
                         f"consent recorded on host {prefix}")  # fmt: skip
    # Each host's folder holds its own participant only; every request went through nginx.
    assert [len(s.list()) for s in stores] == [1, 1]
    log = (tmp_path / "access.log").read_text()
    assert '"GET /s/a1/" 200' in log and '"GET /s/b1/" 200' in log, log
    assert '"GET /s/a1" 101' in log and '"GET /s/b1" 101' in log, log
    assert all(token not in log for _, token in tokens)
