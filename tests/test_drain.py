"""Draining a host for a restart (serving/drain.py): the front sends it no new arrival, its own
participants still reach it, and `study-server drain` returns once none of them is in session.

In-process and real: two hosts' entries (web/workers.py's handler with their HostLoad, on
loopback ports, each on its own data folder) answer the real Front over HTTP, as on two
machines behind `study-server front`.
"""

from __future__ import annotations

import contextlib
import threading
import urllib.parse

import pytest
from helpers import host_entry, in_session, shipped_smoke, wait_for

from study_server.server.storage import ParticipantStore
from study_server.serving.drain import DrainConfig, draining
from study_server.serving.front import Front
from study_server.serving.shard import mark_host

ID = "PROLIFIC_PID"


def arrival(n: int) -> tuple[dict, str]:
    params = {"study": "smoke", ID: f"5f0c3a9d2e7b4c1a8f6e0d{n:02d}"}
    return params, urllib.parse.urlencode(params)


def test_a_draining_host_takes_no_new_arrival_and_finishes_its_sessions(tmp_path, capsys):
    protocol = shipped_smoke()
    with contextlib.ExitStack() as stack:
        ref_a, a = stack.enter_context(host_entry(tmp_path / "a", "a", 3))
        ref_b, b = stack.enter_context(host_entry(tmp_path / "b", "b", 3))
        mine, token = in_session(a, protocol)  # a's participant, in session
        for _ in range(2):
            in_session(b, protocol)
        front = Front([ref_a, ref_b], ID, max_wait_s=60)
        assert front.place(*arrival(1)) == "a"  # a has the more free places (2 against 1)
        drain = threading.Thread(
            target=DrainConfig(data=a.root, poll_s=0.05, wait_s=60).run, daemon=True
        )
        drain.start()
        wait_for(lambda: draining(a.root), 10, "the mark")
        # New arrivals go elsewhere, though a has more free places; with b full they wait.
        assert front.place(*arrival(2)) == "b"
        assert front.place(*arrival(3)) is None
        # a's own participant still reaches it, to finish their session there.
        assert front.place({"p": token}, f"p={token}") == "a"
        wait_for(lambda: "draining, 1 participant in session" in capsys.readouterr().out, 10,
                 "the count")  # fmt: skip
        assert drain.is_alive()  # waits for them
        a.withdraw(mine.id, "", False)  # their session ends
        drain.join(10)
        assert not drain.is_alive()
        assert "drained, nobody in session: restart serve now" in capsys.readouterr().out
        assert draining(a.root)  # until the restart (serve's start) or drain --off
        DrainConfig(data=a.root, off=True).run()
        assert not draining(a.root)
        assert front.place(*arrival(4)) == "a"


def test_drain_gives_up_after_its_wait_and_stays_draining(tmp_path, capsys):
    mark_host(tmp_path, "b")
    store = ParticipantStore(tmp_path)
    in_session(store, shipped_smoke())
    with pytest.raises(SystemExit) as stopped:
        DrainConfig(data=tmp_path, poll_s=0.05, wait_s=0.2).run()
    assert stopped.value.code == 1 and draining(tmp_path)
    assert "still 1 in session after 0 s; it stays draining" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="no such folder"):
        DrainConfig(data=tmp_path / "nowhere").run()
