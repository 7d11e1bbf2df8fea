"""The monitor's connections, against the real ``MonitorApp`` (its own viser server in this
process) and real websocket clients speaking viser's protocol (``clients.page_client``): a page
that never sends its key costs no thread (the participant app's worker, shared), and the
monitor's port has the participant port's gate (web/gate.py)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading

import pytest
import websockets
from helpers import until
from websockets.exceptions import InvalidStatus
from websockets.frames import CloseCode

from study_server.clients.page_client import MonitorPage
from study_server.server.registry import SessionRegistry
from study_server.server.storage import ParticipantStore
from study_server.web.monitor import MonitorApp


def _monitor_threads() -> int:
    return sum(t.name.startswith("monitor-client-") for t in threading.enumerate())


@pytest.fixture
def monitor(protocol, tmp_path):
    registry = SessionRegistry(ParticipantStore(tmp_path / "participants"), protocol)
    app = MonitorApp(registry, port=0, refresh_s=0.3)
    try:
        yield app
    finally:
        app.stop()
        registry.close_all()


def test_a_monitor_page_that_never_sends_its_key_gets_no_thread(monitor):
    """Before: every connection started its worker at once (300 idle ones, 300 threads),
    a fix the participant app had and the monitor's copy of the worker missed."""

    async def main():
        url = monitor.url().split("?")[0]
        idle = [await MonitorPage(url, None).connect() for _ in range(5)]
        await until(lambda: len(monitor.clients) == 5, 20, "five monitor clients")
        await asyncio.gather(*(c.attached.wait() for c in idle))
        assert _monitor_threads() == 0
        keyed = await MonitorPage(url, None).connect()
        await asyncio.wait_for(keyed.attached.wait(), 20)
        await keyed.send_key(monitor.secret)
        await until(lambda: any(c.authorized for c in monitor.clients.values()), 20, "the key")
        assert _monitor_threads() == 1
        for c in [*idle, keyed]:
            await c.close()

    asyncio.run(main())


def test_the_monitor_port_has_the_participant_ports_gate(monitor, caplog):
    """Before: the monitor's viser server had no gate: a page of any origin could connect, a
    40 MB message was read whole (a participant's p99 went from 20 to 67 ms) and every wrong
    key was one log line. Now: the Origin check, the size limit and counted log lines."""
    caplog.set_level(logging.WARNING, logger="study_server.web.gate")

    async def main():
        url = monitor.url().split("?")[0]
        with pytest.raises(InvalidStatus) as refused:
            await MonitorPage(url, None, origin="https://evil.example").connect()
        assert refused.value.response.status_code == 403
        big = await MonitorPage(url, None).connect()
        with contextlib.suppress(websockets.ConnectionClosed):
            await big.ws.send(b"\0" * (1 << 20))  # 1 MiB: over the 64 KiB limit
        await asyncio.wait_for(big.closed.wait(), 20)
        assert big.ws.protocol.close_rcvd.code == CloseCode.MESSAGE_TOO_BIG
        for _ in range(6):  # six pages with a wrong key: one line
            c = await MonitorPage(url, None).connect()
            await asyncio.wait_for(c.attached.wait(), 20)
            await c.send_key("not the key")
            await until(lambda c=c: any(m.refused for m in monitor.clients.values()), 20)
            await c.close()
        await until(lambda: monitor.refusals == 6, 20, "six refusals")

    asyncio.run(main())
    assert monitor.gate.refused["origin"] == 1 and monitor.gate.refused["oversize"] == 1
    lines = [r.getMessage() for r in caplog.records if "wrong key" in r.getMessage()]
    assert len(lines) == 1, lines
