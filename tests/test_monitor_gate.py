"""The monitor's connections, against the real ``MonitorApp`` (its own viser server in this
process) and real websocket clients speaking viser's protocol (``bench.page_client``): a page
that never sends its key costs no thread (the participant app's worker, shared)."""

from __future__ import annotations

import asyncio
import json
import re
import threading
import time
from typing import Any

import pytest
from helpers import shipped_smoke

from study_server.bench.page_client import PageClient
from study_server.server.registry import SessionRegistry
from study_server.server.storage import ParticipantStore
from study_server.web.monitor import MonitorApp

_UUID = re.compile(r'\}\)\s*\("([^"]+)"\);\s*$')  # monitor.js's closing call with the key's input


@pytest.fixture(scope="module")
def protocol():
    return shipped_smoke()


class MonitorPage(PageClient):
    """A monitor page without a browser: learns the hidden key input's uuid from monitor.js
    (``attached``) and sends what it sends, once, with ``send_key``."""

    def _on(self, m: dict[str, Any]) -> None:
        super()._on(m)
        if m.get("type") == "RunJavascriptMessage":
            found = _UUID.search(m["source"])
            if found is not None:
                self.uuid = found.group(1)
                self.attached.set()

    async def send_key(self, key: str, watch: str = "") -> None:
        await self.send_value(json.dumps({"k": key, "w": watch}))


async def until(pred, timeout: float = 20.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        await asyncio.sleep(0.02)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")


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
