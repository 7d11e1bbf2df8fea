"""Several hosts behind one https address, for real: network namespaces as the hosts.

Each test host (tests/netns_hosts.py) is a network namespace with an address of its own and its
own `study-server serve` on its own data folder; Debian's nginx, in this namespace, holds the
TLS certificate (made with ``openssl`` here) and routes by path prefix with the configuration
``study-server deploy-nginx`` writes; headless Chromium opens the pages through it. Traffic goes
only to loopback and to these namespaces' link-local addresses.
"""

from __future__ import annotations

import contextlib
import http.client
import ssl
import subprocess
import sys
import urllib.parse
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import (
    SMOKE,
    click,
    free_port,
    listening,
    nginx_missing,
    running_nginx,
    self_signed_certificate,
    shipped_smoke,
    site,
    wait_for,
)
from netns_hosts import Host, netns_missing, network_hosts
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as ws_connect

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


def refused_origin(url: str) -> None:
    """A websocket handshake through the front from a page of another site: the server behind
    refuses it (403) and logs one line naming the address it believes it came from."""
    ctx = ssl.create_default_context()
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE  # the test's own certificate
    with pytest.raises(InvalidStatus) as refused:
        ws_connect(url, ssl=ctx, origin="https://elsewhere.example", open_timeout=30).close()
    assert refused.value.response.status_code == 403


def get(url: str) -> tuple[int, str]:
    parts = urllib.parse.urlsplit(url)
    ctx = ssl.create_default_context()
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    conn = http.client.HTTPSConnection(parts.hostname, parts.port, timeout=30, context=ctx)
    try:
        conn.request("GET", f"{parts.path}?{parts.query}")
        resp = conn.getresponse()
        return resp.status, resp.read().decode("utf-8", "replace")
    finally:
        conn.close()


def test_hosts_behind_one_front_by_path_prefix(new_page, tmp_path):
    """Two hosts, a page on each through the front: /s/a1/ reaches host a's server and its
    websocket, /s/b1/ host b's (each participant lives in their own host's data folder). Host a
    trusts the front (--trusted-proxy), so it sees the client's own address; host b does not,
    so every client is the front to it. Then host b goes down: its page says the study is
    restarting, and no log nginx wrote holds a code or a recruiting ID."""
    protocol = shipped_smoke()
    port = free_port()
    recruiting_id = "5f0c3a9d2e7b4c1a8f6e0d29"
    with network_hosts(2) as hosts, contextlib.ExitStack() as stack:
        a, b = hosts
        conf, public, https = front_site(tmp_path, hosts, port, f"{a.address}:{port}")
        stores, tokens = [], []
        for name in "ab":
            store = ParticipantStore(tmp_path / f"data-{name}")
            stores.append(store)
            tokens.append(store.create(protocol))
        log_a = stack.enter_context(
            serve_on(a, tmp_path / "data-a", port, public, "--trusted-proxy", a.gateway)
        )
        serving_b = serve_on(b, tmp_path / "data-b", port, public)
        log_b = serving_b.__enter__()
        try:
            stack.enter_context(running_nginx(tmp_path, conf, (https,)))
            for prefix, store, (record, token) in zip(("a1", "b1"), stores, tokens, strict=True):
                page = new_page(ignore_https_errors=True)  # the test's own certificate
                page.goto(f"{public}/s/{prefix}/?p={token}")
                page.get_by_role("button", name="I agree").wait_for(timeout=120_000)
                click(page, "I agree")
                wait_for(lambda s=store, r=record: s.status(r.id) == "instructions", 30,
                         f"consent recorded on host {prefix}")  # fmt: skip
            wss = public.replace("https://", "wss://")
            refused_origin(f"{wss}/s/a1")
            refused_origin(f"{wss}/s/b1")
            wait_for(lambda: "origin 'https://elsewhere.example'" in log_a.read_text(), 30,
                     "host a's refusal line")  # fmt: skip
            wait_for(lambda: "origin 'https://elsewhere.example'" in log_b.read_text(), 30,
                     "host b's refusal line")  # fmt: skip
        finally:
            serving_b.__exit__(None, None, None)
        # Host b is down; its participant's page and the open link say so, through the front.
        for url in (f"{public}/s/b1/?p={tokens[1][1]}",
                    f"{public}/s/b1/?study=smoke&PROLIFIC_PID={recruiting_id}"):  # fmt: skip
            status, body = get(url)
            assert status == 503 and "The study is restarting" in body, (status, body)
    # Each host's folder holds its own participant only; every request went through nginx.
    assert [len(s.list()) for s in stores] == [1, 1]
    # Host a believed the front's X-Forwarded-For: the client's own (loopback) address; host b
    # saw every client as the front's address on its link.
    assert "websocket from 127.0.0.1 refused: origin" in log_a.read_text()
    assert f"websocket from {b.gateway} refused: origin" in log_b.read_text()
    log = (tmp_path / "access.log").read_text()
    assert '"GET /s/a1/" 200' in log and '"GET /s/b1/" 200' in log, log
    assert '"GET /s/a1" 101' in log and '"GET /s/b1" 101' in log, log
    assert '"GET /s/b1/" 503' in log and "upstream_status=502" in log, log
    # No log nginx wrote (its access and error logs, the study's and its own) holds a code or
    # the recruiting ID, though the outage's requests carried them in their query strings.
    logs = {p.name: p.read_text() for p in tmp_path.glob("*.log") if not p.name.startswith("serve")}
    assert {"access.log", "study-error.log", "error.log"} <= set(logs), sorted(logs)
    for name, text in logs.items():
        for secret in (tokens[0][1], tokens[1][1], recruiting_id):
            assert secret not in text, f"{secret} in nginx's {name}"
