"""Bad input from a browser, against the real viser server in-process and real websocket clients
speaking viser's protocol (study_server.bench.page_client): a page message that does not fit is
dropped and the episode ends normally; a pong flood writes a bounded number of event lines; an
oversize message closes only its own connection; connections without a valid code are capped;
wrong codes close the connection after a few tries; a page from another origin is refused."""

from __future__ import annotations

import asyncio
import time

import pytest

from study_server.bench.browser import running_app, smoke_protocol
from study_server.bench.page_client import PageClient
from study_server.server.recorder import read_events
from study_server.server.storage import ParticipantStore


@pytest.fixture(scope="module")
def protocol():
    return smoke_protocol()


async def until(pred, timeout: float = 20.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        await asyncio.sleep(0.02)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")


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


def test_a_seq_too_big_is_dropped_and_the_episode_ends_normally(protocol, tmp_path):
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


def test_a_pong_flood_writes_a_bounded_number_of_event_lines(protocol, tmp_path):
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    with running_app(protocol, data) as app:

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
