"""Several hosts behind one https address, for real: network namespaces as the hosts.

Each test host (study_server/rigs/netns_hosts.py) is a network namespace with an address of
its own and its own `study-server serve` on its own data folder; Debian's nginx, in this
namespace, holds the TLS certificate (made with ``openssl`` here) and routes by path prefix
with the configuration ``study-server deploy-nginx`` writes; headless Chromium opens the pages
through it. Traffic goes only to loopback and to these namespaces' link-local addresses.
"""

from __future__ import annotations

import contextlib
import dataclasses
import http.client
import ssl
import subprocess
import sys
import time
import urllib.parse
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from helpers import (
    RECRUITMENT,
    SMOKE,
    click,
    free_port,
    nginx_missing,
    running_nginx,
    self_signed_certificate,
    shipped_smoke,
    site,
    wait_for,
)
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as ws_connect

from study_server.rigs.netns_hosts import Host, netns_missing, network_hosts
from study_server.rigs.nginx_rig import wait_listening
from study_server.server.storage import ParticipantStore
from study_server.serving.front import WAIT_PARAM, HostRef, ask
from study_server.serving.host import LOAD_PATH
from study_server.serving.monitor_all import MonitorConfig
from study_server.serving.shard import mark_host

_why_not = nginx_missing() or netns_missing()
pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(_why_not is not None, reason=str(_why_not)),
]


@dataclasses.dataclass
class Serving:
    """A `serve` started in a host's namespace: its log file, and a wait until it listens."""

    host: Host
    proc: subprocess.Popen
    log: Path
    port: int

    def ready(self) -> Path:
        wait_listening([(self.port, self.host.address)], [self.proc], 180, self.log)
        return self.log


@contextlib.contextmanager
def serve_on(
    host: Host, data: Path, port: int, public: str, *extra: str, wait: int | None = None
) -> Iterator[Serving]:
    """`serve` inside ``host``'s namespace on its address, started (several start at once: each
    takes seconds of imports); ``.ready()`` waits until ``wait`` (default ``port``) listens."""
    log = data.parent / f"serve-{host.netns}.log"
    if "--protocol" not in extra:
        extra = ("--protocol", str(SMOKE), *extra)
    argv = [sys.executable, "-m", "study_server.cli", "serve",
            "--data", str(data), "--host", host.address, "--port", str(port),
            "--base-url", public, *extra]  # fmt: skip
    with open(log, "wb") as out:
        proc = host.popen(argv, stdout=out, stderr=subprocess.STDOUT)
    try:
        yield Serving(host, proc, log, wait or port)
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


def watch_across_hosts(board, pids: list[str], page) -> None:
    """The front's board: each host's participant with their process (a1, b1); then host b's
    participant starts an episode and its frames reach the front through b's entry."""

    def rows():
        board.refresh()
        found = {s.participant_id: (s.process, s.phase) for s in board.active()}
        return [found.get(p) for p in pids]

    wait_for(lambda: rows() == [("a1", "instructions"), ("b1", "instructions")], 120,
             "both hosts' participants in the monitor")  # fmt: skip
    assert not [s for s in board.active() if s.problem]
    frames = []
    watch = board.session(pids[1])
    unsubscribe = watch.add_listener(lambda kind, p: kind == "frame" and frames.append(p))
    try:
        click(page, "Start practice")
        page.get_by_text("Press Space to start").first.wait_for(timeout=60_000)
        wait_for(lambda: watch.terrain() is not None, 30, "the terrain at the front")
        page.keyboard.press("Space")
        page.keyboard.down("ArrowUp")
        wait_for(lambda: len(frames) >= 10, 30, "host b's frames at the front")
        page.keyboard.up("ArrowUp")
        assert len({f.lander for f in frames}) > 1 and watch.problem == ""
    finally:
        unsubscribe()


def answers_in_time(address: str, port: int) -> bool:
    """The host's entry answers the front's load question within the front's limit, as the
    front asks it."""
    got = ask(HostRef("?", f"{address}:{port}"), LOAD_PATH)
    return got is not None and got[0] == 200


def get(url: str) -> tuple[int, str, str | None]:
    parts = urllib.parse.urlsplit(url)
    ctx = ssl.create_default_context()
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    conn = http.client.HTTPSConnection(parts.hostname, parts.port, timeout=30, context=ctx)
    try:
        conn.request("GET", f"{parts.path}?{parts.query}")
        resp = conn.getresponse()
        return resp.status, resp.read().decode("utf-8", "replace"), resp.getheader("Location")
    finally:
        conn.close()


def test_hosts_behind_one_front_by_path_prefix(new_page, tmp_path):
    """Two hosts, a page on each through the front: /s/a1/ reaches host a's server and its
    websocket, /s/b1/ host b's (each participant lives in their own host's data folder). Host a
    trusts the front (--trusted-proxy), so it sees the client's own address; host b does not,
    so every client is the front to it. `study-server monitor`'s board on the front shows both
    hosts' participants in one table and host b's game as it plays. Then host b goes down: its
    page says the study is restarting, the monitor a row saying so, and no log nginx wrote
    holds a code or a recruiting ID."""
    protocol = shipped_smoke()
    port, feed_port = free_port(), free_port()
    key_file = tmp_path / "monitor.key"
    monitor = MonitorConfig(hosts=(), key_file=key_file)  # makes the key: copied to the hosts
    monitor.board().stop()
    recruiting_id = "5f0c3a9d2e7b4c1a8f6e0d29"
    with network_hosts(2) as hosts, contextlib.ExitStack() as stack:
        a, b = hosts
        conf, public, https = front_site(tmp_path, hosts, port, f"{a.address}:{port}")
        # nginx first, so that it stops last: stopped while the pages' websockets are open, its
        # graceful stop waits 30 s for them.
        stack.enter_context(running_nginx(tmp_path, conf, (https,)))
        stores, tokens = [], []
        for name in "ab":
            mark_host(tmp_path / f"data-{name}", name)  # as serve --host-id does at start
            store = ParticipantStore(tmp_path / f"data-{name}")
            stores.append(store)
            tokens.append(store.create(protocol))
        feeds = ("--monitor-feed-port", str(feed_port), "--monitor-key-file", str(key_file))
        serving_a = stack.enter_context(serve_on(
            a, tmp_path / "data-a", port, public, "--host-id", "a", "--trusted-proxy",
            a.gateway, "--monitor-host", a.address, *feeds, wait=port + 1,
        ))  # fmt: skip
        serving_b = serve_on(b, tmp_path / "data-b", port, public, "--host-id", "b",
                             "--monitor-host", b.address, *feeds, wait=port + 1)  # fmt: skip
        started_b = serving_b.__enter__()
        try:
            log_a, log_b = serving_a.ready(), started_b.ready()
            monitor.hosts = (f"a={a.address}:{feed_port}", f"b={b.address}:{feed_port}")
            board = monitor.board()
            stack.callback(board.stop)
            pages = []
            for prefix, store, (record, token) in zip(("a1", "b1"), stores, tokens, strict=True):
                page = new_page(ignore_https_errors=True)  # the test's own certificate
                pages.append(page)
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
            watch_across_hosts(board, [r.id for r, _ in tokens], pages[1])
        finally:
            serving_b.__exit__(None, None, None)
        wait_for(lambda: any(s.process == "b" and s.problem.startswith("not answering")
                             for s in board.refresh()[0]), 30, "host b's row")  # fmt: skip
        # Host b is down; its participant's page and the open link say so, through the front.
        for url in (f"{public}/s/b1/?p={tokens[1][1]}",
                    f"{public}/s/b1/?study=smoke&PROLIFIC_PID={recruiting_id}"):  # fmt: skip
            status, body, _ = get(url)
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


MAX_WAIT_S = 60


def open_protocol(tmp_path: Path) -> Path:
    """The smoke protocol with an open link, its texts and copilots where it looks for them."""
    (tmp_path / "protocols").mkdir()
    path = tmp_path / "protocols" / "open.toml"
    path.write_text(SMOKE.read_text(encoding="utf-8") + RECRUITMENT, encoding="utf-8")
    for folder in ("web_assets", "checkpoints"):
        (tmp_path / folder).symlink_to(SMOKE.parents[1] / folder)
    return path


@contextlib.contextmanager
def front_on(
    tmp_path: Path, port: int, protocol: Path, hosts: list[str]
) -> Iterator[Callable[[], None]]:
    """`study-server front` on loopback, as the recipe runs it beside nginx, started; yields a
    wait until it listens."""
    argv = [sys.executable, "-m", "study_server.cli", "front", "--port", str(port),
            "--protocol", str(protocol), "--allow-outside-paths", "--max-wait-s", str(MAX_WAIT_S),
            "--retry-s", "1", "--hosts", *hosts]  # fmt: skip
    with open(tmp_path / "front.log", "wb") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT)

    def ready() -> None:
        wait_listening([(port, "127.0.0.1")], [proc], 120, tmp_path / "front.log")

    try:
        yield ready
    finally:
        proc.terminate()
        proc.wait(30)


def test_the_open_link_spreads_arrivals_waits_when_full_and_passes_a_draining_host(
    new_page, tmp_path
):
    """Two hosts of one place each behind the front: the first open-link arrival goes to host
    a, the second to b (a is full), the third waits on a page that says so and starts on b
    once b's participant is withdrawn; the first ID arriving again (another browser) gets its
    own participant on a back. Then `study-server drain --data <a's folder>`: a's participant
    still reaches a and goes on there until their session ends, and drain exits 0 once a has
    nobody; a new ID, though a has a free place now, waits while b is full and starts on b
    once b frees; one more waits past --max-wait-s and gets the platform's screened-out code.
    Each host numbers its own participants (P001, P10002)."""
    protocol = open_protocol(tmp_path)
    port, front_port = free_port(), free_port()
    ids = [f"5f0c3a9d2e7b4c1a8f6e0d{n:02d}" for n in range(5)]

    def link(n: int) -> str:
        return (f"{public}/?study=smoke&PROLIFIC_PID={ids[n]}&STUDY_ID=s1"
                f"&SESSION_ID=x{n}")  # fmt: skip

    with network_hosts(2) as hosts, contextlib.ExitStack() as stack:
        conf, public, https = front_site(tmp_path, hosts, port, f"127.0.0.1:{front_port}")
        stack.enter_context(running_nginx(tmp_path, conf, (https,)))  # stops last (see above)
        data = {h: tmp_path / f"data-{h}" for h in "ab"}
        servings = [
            stack.enter_context(
                serve_on(
                    h,
                    data[name],
                    port,
                    public,
                    "--host-id",
                    name,
                    "--max-concurrent",
                    "1",
                    "--trusted-proxy",
                    h.gateway,
                    "--protocol",
                    str(protocol),
                    "--allow-outside-paths",
                    wait=port + 1,
                )
            )  # fmt: skip
            for name, h in zip("ab", hosts, strict=True)
        ]
        entries = [f"{n}={h.address}:{port}" for n, h in zip("ab", hosts, strict=True)]
        front_ready = stack.enter_context(front_on(tmp_path, front_port, protocol, entries))
        for serving in servings:
            serving.ready()
        front_ready()
        # The front leaves out a host that takes over ASK_TIMEOUT_S to answer, and a host's
        # first answers can on a loaded machine: the first arrival would go to b (seen once).
        wait_for(lambda: all(answers_in_time(h.address, port) for h in hosts), 60,
                 "both hosts answering the front within its limit")  # fmt: skip
        stores = {h: ParticipantStore(d) for h, d in data.items()}

        def arrive(n: int, host: str | None, extra: str = ""):
            page = new_page(ignore_https_errors=True)  # the test's own certificate
            page.goto(link(n) + extra, timeout=180_000)  # a loaded machine: 40 s seen
            if host is not None:
                page.get_by_role("button", name="I agree").wait_for(timeout=120_000)
                assert urllib.parse.urlsplit(page.url).path == f"/s/{host}1/", page.url
            return page

        arrive(0, "a")
        wait_for(lambda: len(stores["a"].list()) == 1, 30, "host a's participant")
        arrive(1, "b")
        wait_for(lambda: len(stores["b"].list()) == 1, 30, "host b's participant")
        waiting = arrive(2, None)
        waiting.get_by_text("Every place in the study is taken right now").wait_for()
        # A place frees on b (its participant withdrawn): the waiting arrival starts there.
        stores["b"].withdraw("P10002")
        waiting.get_by_role("button", name="I agree").wait_for(timeout=240_000)
        assert urllib.parse.urlsplit(waiting.url).path == "/s/b1/"
        # The same recruiting ID again, in another browser: their own participant, on a.
        again = arrive(0, "a")
        assert len(stores["a"].list()) == 1
        # Host a drained for a restart: its participant still reaches it and goes on there.
        drain = subprocess.Popen(
            [sys.executable, "-m", "study_server.cli", "drain", "--data", str(data["a"]),
             "--poll-s", "0.5", "--wait-s", "300"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        try:
            wait_for(lambda: (data["a"] / "draining.json").exists(), 60, "the drain mark")
            status, _, where = get(link(0))  # their link again, through the front: to a
            assert status == 302 and urllib.parse.urlsplit(where).path == "/s/a/", where
            click(again, "I agree")  # their page, open on a, goes on
            wait_for(lambda: stores["a"].status("P001") == "instructions", 30,
                     "a's participant going on on a")  # fmt: skip
            assert drain.poll() is None  # waits for them
            stores["a"].withdraw("P001")  # their session ends
            out, _ = drain.communicate(timeout=60)
        finally:
            if drain.poll() is None:
                drain.kill()
                drain.wait(10)
        assert drain.returncode == 0, out
        assert "draining, 1 participant in session" in out and "drained, nobody" in out, out
        # a has a free place but drains: a new ID waits while b is full, then starts on b.
        moved = arrive(3, None)
        moved.get_by_text("Every place in the study is taken right now").wait_for()
        stores["b"].withdraw("P10003")
        moved.get_by_role("button", name="I agree").wait_for(timeout=240_000)
        assert urllib.parse.urlsplit(moved.url).path == "/s/b1/"
        # b full, a draining: one more waits, and past the longest wait gets the code. Its page
        # has waited 40 s already by its own parameter (as if reloaded mid-wait), so the test
        # waits 20 s, not 60, for the front's limit.
        late = arrive(4, None, f"&{WAIT_PARAM}={time.time() - (MAX_WAIT_S - 20)}")
        late.get_by_text("Every place in the study is taken right now").wait_for()
        late.get_by_text("No place became free in time").wait_for(timeout=2 * MAX_WAIT_S * 1e3)
        assert "SCREEN01" in late.content()
    assert [r.id for r in stores["a"].list()] == ["P001"]
    assert [r.id for r in stores["b"].list()] == ["P10002", "P10003", "P10004"]
    log = (tmp_path / "access.log").read_text()
    assert all(i not in log for i in ids)
