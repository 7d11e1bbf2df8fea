"""A serving process that dies takes only its own participants down (serving/restarts.py).

The real `serve --workers 2` on loopback, a real browser page on each worker: SIGKILL of one
worker ended the entry (exit 1 in 1.8 s) and with it every worker and every page. Now the dead
worker is restarted on its port, its participant's page reconnects by itself and resumes where
it was, and the other participant's page and session never notice. While it is away its page
says that the connection was lost and their place is kept (web_assets/page.js).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import urllib.parse

import pytest
from helpers import (
    MONITOR_CELLS,
    MONITOR_COLLECT,
    click,
    free_port,
    samples,
    scrape,
    smoke_protocol,
    value,
    wait_for,
)

from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_events
from study_server.server.session.texts import CONNECTION_LOST_TEXT
from study_server.server.storage import ParticipantStore
from study_server.serving.drain import draining, mark
from study_server.serving.study_status import StatusConfig

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def test_a_killed_worker_is_restarted_and_only_its_page_reconnects(new_page, tmp_path):
    # Episodes long enough to watch one (a held main engine flies 2-7 s before it leaves).
    path = smoke_protocol(tmp_path, **{"max_steps = 60": "max_steps = 500"})
    protocol = load_protocol(path)
    data = tmp_path / "data"
    store = ParticipantStore(data)
    people = [store.create(protocol) for _ in range(2)]
    mark(data)  # drained for this restart: the start takes arrivals again
    port, mport, monitor_port = free_port(), free_port(), free_port()
    log = tmp_path / "serve.log"
    cmd = [sys.executable, "-m", "study_server.cli", "serve", "--protocol", str(path),
           "--data", str(data), "--port", str(port), "--workers", "2",
           "--metrics-port", str(mport), "--monitor-port", str(monitor_port)]  # fmt: skip
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
    try:
        ready = wait_for(
            lambda: re.search(r"2 workers on ports (\d+), (\d+) \(pids (\d+), (\d+)\)",
                              log.read_text()) or proc.poll() is not None,  # fmt: skip
            300, "both workers",
        )  # fmt: skip
        assert proc.poll() is None, log.read_text()[-3000:]
        pid_of = {
            int(ready.group(1)): int(ready.group(3)),
            int(ready.group(2)): int(ready.group(4)),
        }
        pages, worker_port = [], []
        for _, token in people:
            page = new_page()
            page.goto(f"http://127.0.0.1:{port}/?p={token}")
            page.get_by_role("button", name="I agree").wait_for(timeout=120_000)
            click(page, "I agree")
            page.get_by_role("button", name="Start practice").wait_for(timeout=60_000)
            pages.append(page)
            worker_port.append(urllib.parse.urlsplit(page.url).port)
        assert sorted(worker_port) == sorted(pid_of)  # one participant on each worker
        # The entry's monitor: both workers' participants in one table, each with its process.
        process = [f"a{p - port}" for p in worker_port]  # worker i is a<i+1>, at port + 1 + i
        link = re.search(r"Monitor, for the experimenter only: (http://\S+)", log.read_text())
        monitor = new_page(1280, 800)
        monitor.goto(link.group(1))
        for (record, _), name in zip(people, process, strict=True):
            wait_for(lambda r=record, n=name: (c := monitor.evaluate(MONITOR_CELLS, r.id))
                     and c["process"] == n and c["phase"] == "instructions", 60,
                     f"{record.id} on {name} in the monitor")  # fmt: skip
        assert not draining(data) and "was draining: this start takes" in log.read_text()
        mark(data)  # drained again: a worker's restart is no start of serve
        (victim, _), (other, _) = people
        t0 = time.monotonic()
        os.kill(pid_of[worker_port[0]], signal.SIGKILL)
        wait_for(lambda: "restarted (pid" in log.read_text() or proc.poll() is not None, 60,
                 "the restart")  # fmt: skip
        assert proc.poll() is None, log.read_text()[-3000:]  # the entry goes on
        # Its page says so while the worker restarts (viser's own page froze in silence); the
        # other page shows nothing of it.
        lost = pages[0].get_by_role("alert").filter(has_text=CONNECTION_LOST_TEXT)
        lost.wait_for(timeout=30_000)
        assert pages[1].get_by_text(CONNECTION_LOST_TEXT).count() == 0
        # Its feed is gone until it is back: the monitor says so in a row, and goes on.
        monitor.get_by_text(f"{process[0]}: not answering").first.wait_for(timeout=30_000)
        assert monitor.evaluate(MONITOR_CELLS, other.id)["process"] == process[1]

        # The dead worker's page reconnects by itself and shows where its participant was.
        def reconnected() -> bool:
            events = read_events(store.dir(victim.id))
            return sum(e["type"] == "browser_connected" for e in events) >= 2

        wait_for(reconnected, 240, "the killed worker's page to reconnect")
        pages[0].get_by_role("button", name="Start practice").wait_for(timeout=60_000)
        lost.wait_for(state="detached", timeout=10_000)
        took = time.monotonic() - t0
        assert draining(data)
        assert store.status(victim.id) == "instructions"
        # The other participant's page never noticed: one connection, never detached.
        events = read_events(store.dir(other.id))
        assert sum(e["type"] == "browser_connected" for e in events) == 1, events
        assert not any(e["type"] == "browser_detached" for e in events), events
        pages[1].get_by_role("button", name="Start practice").wait_for(timeout=10_000)
        assert pages[1].get_by_text(CONNECTION_LOST_TEXT).count() == 0
        # The entry's Prometheus endpoint counts the restart; each worker answers on its own
        # port after it (serving/metrics_endpoint.py), the restarted one again.
        killed = worker_port[0] - port - 1
        entry = samples(scrape(mport)[1])
        assert value(entry, "study_server_worker_restarts_total", worker=str(killed)) == 1
        assert value(entry, "study_server_worker_restarts_total", worker=str(1 - killed)) == 0
        assert value(entry, "study_server_worker_up", worker="0") == 1
        assert value(entry, "study_server_process_info", role="entry", host="", protocol="smoke")
        for i in (0, 1):
            worker = samples(scrape(mport + 1 + i)[1])
            assert value(worker, "study_server_participants", phase="instructions") == 1
        # `study-server status`: the entry and the workers it names, in one table.
        rows = StatusConfig(hosts=(f"a=127.0.0.1:{mport}",), interval_s=0.5).rows()
        roles = ("entry", "serve", "serve")
        assert [(r.process, r.role, r.up) for r in rows] == [
            *((f"127.0.0.1:{mport + i}", role, True) for i, role in enumerate(roles)),
            ("all", "total", True),
        ]
        assert rows[-1].participants == 2 and rows[-1].restarts == 1
        print(f"killed worker's page back at its place {took:.1f} s after SIGKILL")
        # The restarted worker's feed is found again; then the experimenter watches the other
        # participant, who starts their first episode: their game moves on the monitor.
        wait_for(lambda: (c := monitor.evaluate(MONITOR_CELLS, victim.id))
                 and c["process"] == process[0] and c["phase"] == "instructions", 60,
                 "the restarted worker's participant in the monitor")  # fmt: skip
        assert monitor.get_by_text("not answering").count() == 0
        monitor.locator("input[role='combobox']:visible").first.click(timeout=10_000)
        monitor.get_by_role("option", name=other.id).click(timeout=10_000)
        monitor.get_by_text(f"Watching {other.id}").first.wait_for(timeout=30_000)
        monitor.evaluate(MONITOR_COLLECT)
        click(pages[1], "Start practice")
        pages[1].get_by_text("Press Space to start").first.wait_for(timeout=60_000)

        def started() -> bool:
            # A start counts once the page has reported its break page drawn: on a loaded CI
            # machine one Space came before that report and was (rightly) ignored.
            if any(e["type"] == "episode_start" for e in read_events(store.dir(other.id))):
                return True
            pages[1].keyboard.press("Space")
            time.sleep(0.5)
            return False

        wait_for(started, 60, "the other participant's episode to start")

        def seen_moving() -> bool:
            # Up held flies 2-7 s before the lander leaves; a starved monitor page may not show
            # five of its positions in that time, so the next episode is started and flown too.
            if monitor.evaluate("() => window.__landerSeen.size") >= 5:
                return True
            pages[1].keyboard.press("Space")  # ignored while an episode plays
            pages[1].keyboard.down("ArrowUp")
            time.sleep(2)
            pages[1].keyboard.up("ArrowUp")
            return False

        wait_for(seen_moving, 120, "five positions of the other participant's lander")
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
