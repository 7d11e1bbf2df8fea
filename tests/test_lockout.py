"""Nobody can lock the others out (issue 31), against the real viser server in-process and real
websocket clients (``clients.page_client``), hostile ones included: loopback only, bounded loops
that stop by themselves. Idle sockets held at the cap give their room to a participant with a
valid link; a page message that does not fit (a camera with no height, a frame that is no
message) is dropped before viser reads it; the log stays bounded under wrong codes and garbage."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

import msgspec
import pytest
from helpers import until
from websockets.asyncio.client import connect as ws_connect
from websockets.exceptions import InvalidStatus

from study_server.clients.page_client import SUBPROTOCOL, PageClient, camera_message, ws_url
from study_server.server.storage import ParticipantStore
from study_server.web.app import StudyApp
from study_server.web.gate import IDLE_AFTER_S, GateLimits
from study_server.web.viser_internals import messages


@contextlib.contextmanager
def gate_app(protocol, data, **limits):
    app = StudyApp(protocol, ParticipantStore(data), host="127.0.0.1", port=0,
                   limits=GateLimits(**limits))  # fmt: skip
    try:
        yield app
    finally:
        app.stop()


async def hold_idle(url: str, n: int, stop: asyncio.Event, forwarded_for: str | None = None):
    """``n`` websockets that never send a code, each reopened as soon as the server closes it,
    until ``stop`` (or 60 s); returns how many were opened in all."""
    opened = 0
    deadline = time.monotonic() + 60.0

    async def one() -> None:
        nonlocal opened
        while not stop.is_set() and time.monotonic() < deadline:
            try:
                c = await PageClient(url, None, forwarded_for=forwarded_for).connect()
            except InvalidStatus:
                await asyncio.sleep(0.2)
                continue
            opened += 1
            closed = asyncio.create_task(c.closed.wait())
            stopped = asyncio.create_task(stop.wait())
            await asyncio.wait({closed, stopped}, return_when=asyncio.FIRST_COMPLETED)
            closed.cancel()
            stopped.cancel()
            await c.close()

    await asyncio.gather(*(one() for _ in range(n)))
    return opened


@pytest.mark.parametrize("hostile", [("127.0.0.1",), ("203.0.113.7", "203.0.113.8")])
def test_idle_sockets_never_refuse_a_participant_with_a_valid_link(protocol, tmp_path, hostile):
    """Before: the cap full of idle sockets refused every new participant (503) until one of
    them was closed at max_unauthenticated_s (the issue: 29 of 30 refused over 150 s). Now the
    oldest idle one (open past IDLE_AFTER_S without a code, from the address holding the most)
    is closed for the newcomer, and the hostile client's reopened socket cannot close its own
    others in turn. ``hostile``: this machine, or two addresses behind the TLS proxy; the
    participants come from addresses of their own."""
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    people = [store.create(protocol) for _ in range(5)]
    limits = dict(max_unauthenticated=4, max_unauthenticated_per_address=2,
                  max_connects_per_min=100)  # fmt: skip
    with gate_app(protocol, data, **limits) as app:

        async def main():
            stop = asyncio.Event()
            n = 4 // len(hostile)
            xff = [None if a == "127.0.0.1" else a for a in hostile]
            idle = [asyncio.create_task(hold_idle(app.url(), n, stop, a)) for a in xff]
            await until(lambda: len(app.clients) == 4, 20, "the idle sockets")
            await asyncio.sleep(IDLE_AFTER_S + 0.5)
            pages = []
            for i, (record, token) in enumerate(people):
                here = f"198.51.100.{i + 1}"
                p = await PageClient(app.url(), token, forwarded_for=here).connect()
                await until(lambda r=record: app.client_for(r.id), 30, f"{record.id} attached")
                pages.append(p)
                # Participants arrive now and then: fewer than the cap per IDLE_AFTER_S (a hostile
                # client reopening each socket at once then never holds only young ones).
                await asyncio.sleep(IDLE_AFTER_S / 4 + 0.3)
            # Each took an idle socket's room; the hostile client's reopened ones were refused.
            assert app.gate.refused["evicted"] == len(people)
            stop.set()
            assert sum(await asyncio.gather(*idle)) == 4 + len(people)  # it did reopen them
            for p in pages:
                assert not p.closed.is_set()
                await p.close()

        asyncio.run(main())


def test_a_burst_of_new_sockets_is_still_refused(protocol, tmp_path):
    """Only idle ones give up their room: sockets opened within IDLE_AFTER_S are not closed
    for a newcomer (a page presents its code within about a second), so the cap still holds."""
    with gate_app(protocol, tmp_path / "participants", max_unauthenticated=3) as app:

        async def main():
            pages = [await PageClient(app.url(), None).connect() for _ in range(3)]
            with pytest.raises(InvalidStatus) as refused:
                await PageClient(app.url(), None).connect()
            assert refused.value.response.status_code == 503
            assert app.gate.refused["capacity"] == 1 and app.gate.refused["evicted"] == 0
            for c in pages:
                await c.close()

        asyncio.run(main())


def _camera(height: int) -> bytes:
    good = camera_message(1600, 900)
    fields = {f: getattr(good, f) for f in good.__dataclass_fields__}
    bad = messages.ViewerCameraMessage(**{**fields, "image_height": height})
    return msgspec.msgpack.encode(bad.as_serializable_dict())


def test_a_camera_with_no_height_is_dropped_and_the_next_one_connects(protocol, tmp_path):
    """Before: a first camera message with image_height = 0 raised ZeroDivisionError in the
    app's connect, and the connection stayed without an app (viser connects a client on its
    first camera message only). Now it is dropped before viser reads it."""
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    with gate_app(protocol, data) as app:

        async def main():
            c = PageClient(app.url(), token)
            c.ws = await ws_connect(ws_url(c.url), subprotocols=[SUBPROTOCOL], max_size=None)
            c._reader = asyncio.create_task(c._read())
            await c.ws.send(_camera(0))
            await c.ws.send(b"\x93not a map")  # msgpack, but not a message
            await c.ws.send("text, not binary")
            await asyncio.sleep(0.5)
            assert len(app.clients) == 0  # no client from a camera with no height
            await c.ws.send(_camera(900))
            await until(lambda: app.client_for(record.id), 20, "the page to attach")
            assert app.gate.refused["frame"] == 3
            await c.close()

        asyncio.run(main())


def test_the_log_stays_bounded_under_wrong_codes_and_garbage_frames(protocol, tmp_path, caplog):
    """Before: one line per wrong code (1,810 lines in 12 s) and a full viser traceback per
    garbage frame; now each kind is counted per client and interval (log_budget.py)."""
    data = tmp_path / "participants"
    ParticipantStore(data).create(protocol)
    caplog.set_level(logging.INFO)
    with gate_app(protocol, data, max_token_tries=5, max_connects_per_min=1000) as app:

        async def main():
            for i in range(6):  # 6 connections x 5 wrong codes each, then closed
                c = await PageClient(app.url(), f"wrong-{i}-0").connect()
                await asyncio.wait_for(c.attached.wait(), 20)
                for k in range(1, 5):
                    await c.send("hello", token=f"wrong-{i}-{k}")
                await asyncio.wait_for(c.closed.wait(), 30)
            for _ in range(6):  # 6 connections x 20 garbage frames
                c = await PageClient(app.url(), None).connect()
                for _ in range(20):
                    await c.ws.send(b"\xc1garbage")  # 0xc1: never used in msgpack
                await asyncio.sleep(0.2)
                assert not c.closed.is_set()  # dropped, the connection stays
                await c.close()
            await until(lambda: app.gate.refused["frame"] == 120, 20, "every frame counted")

        asyncio.run(main())
    text = [r.getMessage() for r in caplog.records]
    assert not [r for r in caplog.records if r.exc_info], "a traceback was logged"
    wrong = [t for t in text if "link code not recognised" in t]
    frames = [t for t in text if "frame dropped unread" in t]
    assert len(wrong) == 1 and len(frames) == 1, (wrong, frames)
    assert app.gate.refused["token_tries"] == 6
    assert sum(len(t) for t in text) < 20_000
