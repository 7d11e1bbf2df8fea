"""`serve --workers N` (web/workers.py): the real server processes, real websocket pages.

A participant's link on the entry port is sent to one worker, always the same one, newcomers to the
least loaded; the page (``clients.ws_participant``: viser's protocol as the browser speaks it) then
attaches to its session on that worker; SIGTERM stops the entry and every worker within the timeout
(a worker that does not stop is killed).
"""

from __future__ import annotations

import asyncio
import http.client
import os
import re
import signal
import subprocess
import sys
import time
import urllib.parse
from pathlib import Path

import pytest
from helpers import SMOKE, free_port

from study_server.clients.ws_participant import WsParticipant
from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_events
from study_server.server.storage import ParticipantStore
from study_server.serving.routes import process_url
from study_server.web.workers import STOP_S, _request_host, child_args, worker_location

START_S = 300.0  # two workers importing torch and viser on a loaded machine


def _location(port: int, token: str) -> str:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.request("GET", f"/?p={urllib.parse.quote(token)}")
    resp = conn.getresponse()
    assert resp.status == 302
    conn.close()
    return resp.getheader("Location")


def _wait_line(log: Path, pattern: str, proc: subprocess.Popen, timeout: float) -> re.Match:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        match = re.search(pattern, log.read_text())
        if match:
            return match
        assert proc.poll() is None, log.read_text()[-3000:]
        time.sleep(0.5)
    raise TimeoutError(f"no {pattern!r} in the output:\n{log.read_text()[-3000:]}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_child_args_pass_every_option_but_the_workers():
    from study_server.web.serve import ServeConfig

    cfg = ServeConfig(data=Path("d"), port=9000, allow_outside_paths=True, workers=3)
    args = child_args(cfg, 9005)
    assert args[0] == "serve" and "--workers" not in args
    assert args[args.index("--port") + 1] == "9005"
    assert args[args.index("--data") + 1] == "d"
    assert "--allow-outside-paths" in args and "--lock" not in args
    # The monitor is the entry's: a worker answers it on loopback only (serving/monitor_all.py).
    cfg = ServeConfig(data=Path("d"), workers=2, monitor_port=8090, monitor_host="10.0.0.2",
                      monitor_feed_port=8095, monitor_key_file=Path("k"))  # fmt: skip
    args = child_args(cfg, 8081)
    assert not [a for a in args if a.startswith("--monitor")], args
    # Behind the front every worker keeps the public address: its pages' origin is the front's.
    cfg = ServeConfig(data=Path("d"), base_url="https://study.example.org", workers=2)
    args = child_args(cfg, 8082)
    assert args[args.index("--base-url") + 1] == "https://study.example.org"


@pytest.mark.slow
def test_workers_route_each_participant_and_stop_on_sigterm(tmp_path):
    protocol = load_protocol(SMOKE)
    store = ParticipantStore(tmp_path / "data")
    tokens = [store.create(protocol)[1] for _ in range(3)]
    port = free_port()
    log = tmp_path / "serve.log"
    cmd = [sys.executable, "-m", "study_server.cli", "serve", "--protocol", str(SMOKE),
           "--data", str(tmp_path / "data"), "--port", str(port), "--workers", "2"]  # fmt: skip
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
    try:
        ready = _wait_line(log, r"2 workers on ports (\d+), (\d+) \(pids (\d+), (\d+)\)", proc,
                           START_S)  # fmt: skip
        worker_ports = {int(ready.group(1)), int(ready.group(2))}
        pids = [int(ready.group(3)), int(ready.group(4))]
        where = [_location(port, t) for t in tokens]
        ports = [urllib.parse.urlsplit(u).port for u in where]
        assert set(ports) == worker_ports  # both workers get participants
        assert ports[2] == ports[0]  # the third goes to the less loaded of the two (tie: first)
        assert [_location(port, t) for t in tokens] == where  # sticky: a reload lands there again
        assert urllib.parse.urlsplit(_location(port, "nobody")).port in worker_ports

        async def attach() -> None:
            stop = asyncio.Event()
            pages = [WsParticipant(u, t) for u, t in zip(where[:2], tokens[:2], strict=True)]
            tasks = [asyncio.create_task(p.run(stop)) for p in pages]
            deadline = time.monotonic() + 120
            pdirs = [tmp_path / "data" / r.id for r in (store.by_token(t) for t in tokens[:2])]
            while time.monotonic() < deadline:
                phases = [[e.get("phase") for e in read_events(d)] for d in pdirs]
                if all("instructions" in ph for ph in phases):  # consent clicked on each page
                    break
                await asyncio.sleep(0.2)
            stop.set()
            await asyncio.gather(*tasks)
            assert all("instructions" in ph for ph in phases), phases

        asyncio.run(attach())
        assert all(_alive(pid) for pid in pids)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(STOP_S + 30)
        assert time.monotonic() - t0 < STOP_S + 30
        assert proc.returncode == 0, log.read_text()[-3000:]
        deadline = time.monotonic() + 10
        while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(pid) for pid in pids)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


@pytest.mark.slow
def test_workers_must_be_positive(tmp_path):
    cmd = [sys.executable, "-m", "study_server.cli", "serve", "--protocol", str(SMOKE),
           "--data", str(tmp_path), "--workers", "0"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "--workers must be >= 1" in out.stderr + out.stdout


@pytest.mark.slow
def test_a_worker_dies_with_its_parent(tmp_path):
    """A worker is started with PR_SET_PDEATHSIG: the parent killed outright (no chance to stop
    them) still takes its workers along."""
    script = (
        "import subprocess, sys, time\n"
        "from study_server.web.workers import _die_with_parent\n"
        "p = subprocess.Popen(['sleep', '120'], preexec_fn=_die_with_parent)\n"
        "print(p.pid, flush=True)\n"
        "time.sleep(120)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        assert _alive(child)
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 10
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(child)
    finally:
        if parent.poll() is None:
            parent.kill()


def test_the_redirect_behind_the_front_is_the_workers_path_on_the_public_address():
    """Behind a TLS proxy (``--base-url https://...``) the entry sent pages to the worker's own
    port on the public host (every worker port exposed, a proxy line per port); it now sends
    them to the worker's path prefix on the one public address, which nginx routes."""
    base = "https://study.example.org"
    assert process_url(base, "a", 1, "p=ab-c") == "https://study.example.org/s/a2/?p=ab-c"
    assert process_url(base + ":8443/", "b", 0, "") == "https://study.example.org:8443/s/b1/"
    # Without a base URL: the worker's port on the host the browser asked for, as before.
    assert worker_location("localhost", 8081, "p=t") == "http://localhost:8081/?p=t"
    assert worker_location("localhost", 8081, "") == "http://localhost:8081/"


def test_an_ipv6_address_keeps_its_brackets_in_the_redirect():
    """urllib's ``hostname`` takes an IPv6 address's brackets off: the redirect (and each
    worker's base URL) went to ``https://2001:db8::1:8081/``, which no browser can open."""
    assert process_url("https://[2001:db8::1]:8443", "a", 0, "p=a") == (
        "https://[2001:db8::1]:8443/s/a1/?p=a"
    )
    assert worker_location("::1", 8082, "") == "http://[::1]:8082/"
    # The Host header's forms: a name or an address, with or without a port.
    assert _request_host("[::1]:8080", "127.0.0.1") == "::1"
    assert _request_host("[::1]", "127.0.0.1") == "::1"
    assert _request_host("Study.Example.org:80", "127.0.0.1") == "study.example.org"
    assert _request_host("[::1", "127.0.0.1") == "127.0.0.1"  # malformed: the server's name
    assert _request_host(None, "127.0.0.1") == "127.0.0.1"
