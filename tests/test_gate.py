"""Bad input from a browser, against the real viser server in-process and real websocket clients
speaking viser's protocol (study_server.clients.page_client): a page message that does not fit is
dropped and the episode ends normally; a pong flood writes a bounded number of event lines; an
oversize message closes only its own connection; connections without a valid code are capped;
wrong codes close the connection after a few tries; a page from another origin is refused."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import subprocess
import sys
import threading
import time

import pytest
import websockets
from helpers import running_app, until
from websockets.exceptions import InvalidStatus
from websockets.frames import CloseCode

from study_server.clients.page_client import PageClient
from study_server.server.recorder import read_events
from study_server.server.storage import ParticipantStore
from study_server.web.app import StudyApp
from study_server.web.gate import GateLimits, OriginPolicy, check_serve_address, exposure


async def to_first_episode(c: PageClient) -> None:
    """Consent, instructions, then start the first practice episode; returns once it plays."""
    await asyncio.wait_for(c.attached.wait(), 20)
    await c.click("I agree")
    await c.click("Start practice")
    stop = asyncio.Event()
    player = asyncio.create_task(c.play(stop, keys_every_s=0.05))
    try:
        await until(lambda: c.segment, 60, "the first episode to start")
    finally:
        stop.set()
        await player


def test_a_seq_too_big_is_dropped_and_the_episode_ends_normally(protocol, tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="study_server.web.keys")
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    with running_app(protocol, data) as app:

        async def main():
            c = await PageClient(app.url(), token).connect()
            await to_first_episode(c)
            session = app.registry.get(token)
            assert session.view().phase == "playing"
            # JSON.stringify(1e20) is "100000000000000000000": an integer to json.loads.
            await c.send("keys", mask=1, seq=10**20, te=time.time() * 1e3)
            await c.send("keys", mask=1, seq=2**63, te=time.time() * 1e3)
            await until(lambda: session.view().phase == "break", 30, "the episode's end")
            client = app.client_for(record.id)
            assert client.bridge.dropped == 2
            await c.close()

        asyncio.run(main())
    events = read_events(data / record.id)
    ends = [e for e in events if e["type"] == "episode_end"]
    assert [e["episode_key"] for e in ends] == ["b0e01a1"]
    assert not [e for e in events if e["type"] == "error"]
    # Logged once per client, however many are dropped.
    dropped = [r for r in caplog.records if "page message dropped" in r.getMessage()]
    assert len(dropped) == 1, [r.getMessage() for r in dropped]


def test_a_pong_flood_writes_a_bounded_number_of_event_lines(protocol, tmp_path):
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    # The rate limit off: a flood the gate lets through must still record nothing.
    with gate_app(protocol, data, max_messages_per_s=10**6) as app:

        async def main():
            c = await PageClient(app.url(), token).connect()
            await asyncio.wait_for(c.attached.wait(), 20)
            session = await until(lambda: app.registry.live(), 20, "the session")
            await until(lambda: app.client_for(record.id), 20, "the page to attach")
            lines = (data / record.id / "events.jsonl").read_text().count("\n")
            for _ in range(2000):
                await c.send("pong", sent=time.time() * 1e3 - 5)
            # Every pong handled (a key message after them arrives after them).
            await c.send("page", state="visible")
            await asyncio.sleep(1.0)
            assert session[0].view().phase == "consent"
            await c.close()
            return lines

        before = asyncio.run(main())
    after = (data / record.id / "events.jsonl").read_text().count("\n")
    # The session's own close adds a couple of lines; 2000 pongs add none.
    assert after - before <= 5, after - before


@contextlib.contextmanager
def gate_app(protocol, data, base_url=None, **limits):
    app = StudyApp(protocol, ParticipantStore(data), host="127.0.0.1", port=0,
                   limits=GateLimits(**limits), base_url=base_url)  # fmt: skip
    try:
        yield app
    finally:
        app.stop()


def _page_threads() -> int:
    return sum(t.name.startswith("web-client-") for t in threading.enumerate())


def test_an_oversize_message_closes_only_its_own_connection(protocol, tmp_path):
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    ends = lambda: [e["type"] for e in read_events(data / record.id)].count("episode_end")  # noqa: E731
    with running_app(protocol, data) as app:

        async def main():
            a = await PageClient(app.url(), token).connect()
            await to_first_episode(a)
            stop = asyncio.Event()
            player = asyncio.create_task(a.play(stop))  # the participant plays on meanwhile
            abuser = await PageClient(app.url(), None).connect()
            try:
                await abuser.ws.send(b"\0" * (40 << 20))  # 40 MiB: under viser's own 50 MiB
            except websockets.ConnectionClosed:
                pass
            await asyncio.wait_for(abuser.closed.wait(), 10)
            assert abuser.ws.protocol.close_rcvd.code == CloseCode.MESSAGE_TOO_BIG
            await until(lambda: app.gate.refused["oversize"] == 1, 10, "the refusal counted")
            # The participant plays on: their next episode is drawn and ends normally.
            frames = a.frames
            await until(lambda: ends() >= 2, 60, "the second episode's end")
            assert a.frames > frames and not a.closed.is_set()
            stop.set()
            await player
            await a.close()

        asyncio.run(main())


def test_a_message_flood_closes_its_connection(protocol, tmp_path):
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    with gate_app(protocol, data, max_messages_per_s=20) as app:

        async def main():
            calm = await PageClient(app.url(), None).connect()
            c = await PageClient(app.url(), token).connect()
            await until(lambda: app.client_for(record.id), 20, "the page to attach")
            for _ in range(200):
                if c.closed.is_set():
                    break
                try:
                    await c.send("pong", sent=1.0)
                except websockets.ConnectionClosed:
                    break
            # A flooding client may not answer the close at once (seen: after an earlier test in
            # the same process); websockets then drops it after its close_timeout, 10 s.
            await asyncio.wait_for(c.closed.wait(), 30)
            assert c.ws.protocol.close_rcvd.code == CloseCode.POLICY_VIOLATION
            assert app.gate.refused["flood"] == 1
            await asyncio.sleep(0.5)
            assert not calm.closed.is_set()  # the other page stays
            await calm.close()

        asyncio.run(main())


def test_connections_without_a_valid_code_are_capped_and_get_no_thread(protocol, tmp_path):
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    with gate_app(protocol, data, max_unauthenticated=3) as app:

        async def main():
            idle = [await PageClient(app.url(), None).connect() for _ in range(3)]
            await until(lambda: len(app.clients) == 3, 20, "three clients")
            assert _page_threads() == 0  # idle pages: no worker thread
            for who in (None, token):  # the fourth is refused at the handshake, whoever it is
                with pytest.raises(InvalidStatus) as refused:
                    await PageClient(app.url(), who).connect()
                assert refused.value.response.status_code == 503
            assert app.gate.refused["capacity"] == 2 and len(app.clients) == 3
            await idle.pop().close()
            p = await PageClient(app.url(), token).connect()  # room again
            await until(lambda: app.client_for(record.id), 20, "the participant to attach")
            # Admitted: the participant no longer counts, so another page fits.
            idle.append(await PageClient(app.url(), None).connect())
            with pytest.raises(InvalidStatus):
                await PageClient(app.url(), None).connect()
            for c in [*idle, p]:
                await c.close()

        asyncio.run(main())


def test_connections_without_a_code_are_closed_in_time_so_nobody_is_locked_out(protocol, tmp_path):
    """Idle sockets held at the cap would refuse every participant for as long as they stay
    open (before: for ever); now each is closed after max_unauthenticated_s, a participant's
    own admitted connection is not, and one address cannot take the whole cap."""
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    limits = dict(max_unauthenticated=3, max_unauthenticated_per_address=2,
                  max_unauthenticated_s=1.5)  # fmt: skip
    with gate_app(protocol, data, **limits) as app:

        async def main():
            far = "203.0.113.7"  # as through the TLS proxy on this machine
            idle = [await PageClient(app.url(), None, forwarded_for=far).connect()]
            idle.append(await PageClient(app.url(), None, forwarded_for=far).connect())
            with pytest.raises(InvalidStatus) as refused:  # that address's share is taken
                await PageClient(app.url(), None, forwarded_for=far).connect()
            assert refused.value.response.status_code == 503
            idle.append(await PageClient(app.url(), None).connect())  # another one may
            with pytest.raises(InvalidStatus):  # the cap: the participant too, for now
                await PageClient(app.url(), token).connect()
            for c in idle:  # the server closes each of them ...
                await asyncio.wait_for(c.ws.wait_closed(), 20)
                assert c.ws.close_code == CloseCode.POLICY_VIOLATION
            assert app.gate.refused["idle"] == 3
            p = await PageClient(app.url(), token).connect()  # ... and the participant is in
            await until(lambda: app.client_for(record.id), 20, "the participant to attach")
            await asyncio.sleep(2.5)  # past the limit: an admitted page stays
            assert p.ws.close_code is None
            await p.close()

        asyncio.run(main())


def test_one_address_may_open_only_so_many_websockets_a_minute(protocol, tmp_path):
    with gate_app(protocol, tmp_path / "participants", max_connects_per_min=3) as app:

        async def main():
            # As through the TLS proxy (on this machine, so its X-Forwarded-For is believed).
            far = "203.0.113.7"
            pages = [await PageClient(app.url(), None, forwarded_for=far).connect()]
            pages += [await PageClient(app.url(), None, forwarded_for=far).connect()]
            pages += [await PageClient(app.url(), None, forwarded_for=far).connect()]
            await pages.pop().close()  # closing one gives no new try: the minute does
            with pytest.raises(InvalidStatus) as refused:
                await PageClient(app.url(), None, forwarded_for=far).connect()
            assert refused.value.response.status_code == 429
            assert dict(app.gate.refused) == {"rate": 1}
            # Another address, and this machine's own pages, are not held back by it.
            pages.append(await PageClient(app.url(), None, forwarded_for="198.51.100.2").connect())
            pages += [await PageClient(app.url(), None).connect() for _ in range(4)]
            for c in pages:
                await c.close()

        asyncio.run(main())


def test_wrong_codes_close_the_connection_after_the_limit(protocol, tmp_path, caplog):
    data = tmp_path / "participants"
    ParticipantStore(data).create(protocol)
    with gate_app(protocol, data, max_token_tries=3) as app:

        async def main():
            c = await PageClient(app.url(), "wrong-code-0").connect()
            await asyncio.wait_for(c.attached.wait(), 20)
            for i in range(1, 10):
                if c.closed.is_set():
                    break
                await c.send("hello", token=f"wrong-code-{i}")
                await asyncio.sleep(0.1)
            # A flooding client may not answer the close at once (seen: after an earlier test in
            # the same process); websockets then drops it after its close_timeout, 10 s.
            await asyncio.wait_for(c.closed.wait(), 30)
            assert c.ws.protocol.close_rcvd.code == CloseCode.POLICY_VIOLATION
            assert app.gate.refused["token_tries"] == 1

        with caplog.at_level(logging.WARNING, logger="study_server.web.gate"):
            asyncio.run(main())
    lines = [r.getMessage() for r in caplog.records if "wrong participant codes" in r.message]
    assert len(lines) == 1 and "wrong-code" not in lines[0]


def test_a_page_from_another_origin_is_refused(protocol, tmp_path):
    data = tmp_path / "participants"
    with gate_app(protocol, data, base_url="https://study.example.org/") as app:

        async def main():
            port = app.port
            local = f"http://127.0.0.1:{port}/"  # app.url() is the base URL
            bad = ["https://evil.example", f"http://evil.example:{port}", "http://127.0.0.1:1"]
            bad += ["https://study.example.org:8443", "null"]
            for origin in bad:
                with pytest.raises(InvalidStatus) as refused:
                    await PageClient(local, None, origin=origin).connect()
                assert refused.value.response.status_code == 403, origin
            good = ["https://study.example.org", "https://STUDY.example.org:443", None]
            good += [f"http://127.0.0.1:{port}", f"http://localhost:{port}"]
            for origin in good:
                c = await PageClient(local, None, origin=origin).connect()
                await c.close()
            assert app.gate.refused["origin"] == 5

        asyncio.run(main())


def test_the_address_served_is_checked_and_warned_about():
    assert OriginPolicy("127.0.0.1", None).allows("http://localhost:8080", 8080)
    assert not OriginPolicy("127.0.0.1", None).allows("http://192.168.1.20:8080", 8080)
    assert OriginPolicy("192.168.1.20", None).allows("http://192.168.1.20:8080", 8080)
    with pytest.raises(ValueError, match="--host 0.0.0.0 needs --base-url"):
        check_serve_address("0.0.0.0", None)
    with pytest.raises(ValueError, match="not an http:// or https:// address"):
        check_serve_address("127.0.0.1", "study.example.org")
    check_serve_address("0.0.0.0", "http://192.168.1.20:8080")
    assert exposure("127.0.0.1", None) is None and exposure("::1", None) is None
    assert exposure("127.0.0.1", "https://study.example.org") is None
    assert "plain http" in exposure("0.0.0.0", "http://192.168.1.20:8080")
    assert exposure("0.0.0.0", "https://study.example.org") is None  # TLS in front


@pytest.mark.slow
def test_serve_on_every_interface_needs_a_base_url(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "study_server.cli", "serve", "--host", "0.0.0.0", "--port", "0",
         "--data", str(tmp_path / "participants")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode != 0
    assert out.stderr.strip().splitlines() == [
        "error: --host 0.0.0.0 needs --base-url, the address participants open (as in "
        "`participant new --base-url`): a page's origin is checked against it"
    ]


@pytest.mark.slow
@pytest.mark.parametrize("base_url", ["http://192.0.2.10:{port}", "https://study.example.org"])
def test_serve_warns_at_start_only_over_plain_http_beyond_loopback(tmp_path, base_url):
    """The running server's start, not just ``exposure()``: on every interface with a plain-http
    base URL it warns once, before it says where to open; with an https one (a TLS proxy in
    front) it does not."""
    from helpers import free_port

    port = free_port()
    log = tmp_path / "serve.log"
    cmd = [sys.executable, "-m", "study_server.cli", "serve", "--host", "0.0.0.0",
           "--port", str(port), "--base-url", base_url.format(port=port),
           "--data", str(tmp_path / "participants")]  # fmt: skip
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while "Ctrl-C stops." not in log.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
    finally:
        proc.terminate()
        proc.wait(60)
    lines = log.read_text().splitlines()
    starts = [i for i, ln in enumerate(lines) if ln.startswith("study-server: protocol")]
    warnings = [ln for ln in lines if ln.startswith("warning: serving on 0.0.0.0")]
    if base_url.startswith("http://"):
        assert len(warnings) == 1 and starts and lines.index(warnings[0]) < starts[0], lines
        assert "plain http" in warnings[0]
    else:
        assert warnings == [] and starts, lines
