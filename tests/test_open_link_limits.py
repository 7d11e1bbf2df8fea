"""Issue 31, "nobody can lock the others out": the open link's creation limits hold for the whole
study and per address. Before, they were one process's memory and global: 20 fake IDs a minute
from one address kept every genuine newcomer at "try again shortly", and with two processes
(``serve --workers 2``, worker ports reachable directly) the per-minute limit doubled.

Real pages over websockets (``PageClient``) from two addresses behind this machine's proxy
(X-Forwarded-For from loopback, as nginx sends it) against the real in-process server, and two
server processes' open links on one data folder.
"""

from __future__ import annotations

import asyncio
import json
import logging
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from helpers import SMOKE, until

from study_server.clients.page_client import PageClient
from study_server.paths import PROJECT
from study_server.server.open_link import OpenLink
from study_server.server.open_link_limits import RECENT
from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore
from study_server.web.app import StudyApp

RECRUITMENT = '\n[recruitment]\nplatform = "prolific"\ncompletion_code = "C1A2B3C4"\n'
FLOODER, NEWCOMER = "203.0.113.7", "198.51.100.9"  # documentation addresses (RFC 5737)


def open_protocol(tmp_path: Path) -> Path:
    path = tmp_path / "protocols" / "open.toml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(SMOKE.read_text(encoding="utf-8") + RECRUITMENT, encoding="utf-8")
    return path


def rid(n: int) -> str:
    return f"{n:024x}"  # the form of a Prolific ID


def test_one_address_flooding_does_not_keep_a_newcomer_from_another_out(tmp_path):
    """8 fake IDs from one address against a per-minute limit of 6: before, they took all 6 and
    the newcomer from another address was asked to try again shortly."""
    protocol = load_protocol(open_protocol(tmp_path), root=PROJECT)
    data = tmp_path / "participants"
    app = StudyApp(protocol, ParticipantStore(data), port=0, open_link_per_minute=6)
    try:

        def pages() -> list[str]:
            return [app.clients[k].pages.page for k in sorted(app.clients)]  # in arrival order

        async def arrive(n: int, address: str) -> PageClient:
            query = {"study": "smoke", "PROLIFIC_PID": rid(n), "SESSION_ID": f"s{n}"}
            c = await PageClient(app.url(), "", forwarded_for=address, query=query).connect()
            await until(lambda: len(pages()) == n + 1 and "connecting" not in pages(), 30)
            return c

        async def main() -> list[str]:
            flood = [await arrive(n, FLOODER) for n in range(8)]  # fake IDs, one a page
            newcomer = await arrive(8, NEWCOMER)
            seen = pages()
            for c in [*flood, newcomer]:
                await c.close()
            return seen

        seen = asyncio.run(main())
    finally:
        app.stop()
    # The flooder got its per-address share (5 in an hour), then "try again shortly"; the
    # newcomer from another address is in (their consent page).
    assert seen == ["consent"] * 5 + ["busy"] * 3 + ["consent"], seen
    assert len(ParticipantStore(data).list()) == 6
    # What the data folder keeps: hashes of the addresses, never an address or an ID.
    text = (data / RECENT).read_text()
    assert FLOODER not in text and NEWCOMER not in text and rid(0) not in text
    assert len({e["by"] for e in json.loads(text)["created"]}) == 2


def test_refused_arrivals_repeated_at_will_write_a_bounded_log(tmp_path, caplog):
    """A source repeating what the open link refuses (fake IDs past the limits, a broken link, a
    study that is not open here) wrote one line each: 200 arrivals, 200 lines. Now a few lines
    per kind and address a minute, the rest counted for the next summary."""
    protocol = load_protocol(open_protocol(tmp_path), root=PROJECT)
    link = OpenLink(ParticipantStore(tmp_path / "participants"), protocol, per_address=2)
    caplog.set_level(logging.INFO, logger="study_server.server.open_link")
    kinds = Counter()
    for n in range(200):
        kinds[link.arrive({"study": "smoke", "PROLIFIC_PID": rid(n)}, "", FLOODER).kind] += 1
        kinds[link.arrive({"study": "smoke", "PROLIFIC_PID": "x"}, "", FLOODER).kind] += 1
        kinds[link.arrive({"study": "other", "PROLIFIC_PID": rid(n)}, "", FLOODER).kind] += 1
    assert kinds == {"created": 2, "busy": 198, "bad_id": 200, "closed": 200}, kinds
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) <= 2 + 3, lines  # the two created, one line for each kind refused


ARRIVALS = """
import json, sys
from study_server.server.open_link import OpenLink
from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore
from study_server.web.app import StudyApp
from study_server.paths import PROJECT
root, path, first = sys.argv[1], sys.argv[2], int(sys.argv[3])
link = OpenLink(ParticipantStore(root), load_protocol(path, root=PROJECT), per_minute=5)
print("ready", flush=True)
sys.stdin.readline()  # both processes arrive at once
kinds = [link.arrive({"study": "smoke", "PROLIFIC_PID": f"{n:024x}"}).kind
         for n in range(first, first + 6)]
print(json.dumps(kinds), flush=True)
"""


@pytest.mark.slow
def test_the_per_minute_limit_holds_for_two_processes_on_one_data_folder(tmp_path):
    """Two server processes' open links on one data folder (as ``serve --workers 2``), 6
    arrivals each at once: 5 created in the minute in all, not 5 each."""
    path = open_protocol(tmp_path)
    root = tmp_path / "participants"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", ARRIVALS, str(root), str(path), str(first)],
            cwd=PROJECT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for first in (0, 100)
    ]
    try:
        for p in procs:
            assert p.stdout.readline().strip() == "ready"
        for p in procs:
            p.stdin.write("go\n")
            p.stdin.flush()
        kinds = [json.loads(p.communicate(timeout=120)[0].strip()) for p in procs]
    finally:
        for p in procs:
            p.kill()
    flat = kinds[0] + kinds[1]
    assert flat.count("created") == 5 and flat.count("busy") == 7, kinds
    assert len(ParticipantStore(root).list()) == 5
    # A third process after them sees the same minute.
    protocol = load_protocol(path, root=PROJECT)
    late = OpenLink(ParticipantStore(root), protocol, per_minute=5).arrive(
        {"study": "smoke", "PROLIFIC_PID": rid(500)}
    )
    assert late.kind == "busy"
