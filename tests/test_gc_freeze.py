"""Serving puts the imports out of the cyclic collector's reach (``gc.freeze``), so that a full
collection does not walk torch's and viser's objects while every participant's game waits for
the GIL (160-330 ms pauses with 8 participants in one process, ``bench --sections load``).

Each case runs in a process of its own: the freeze is process-wide.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
from helpers import REPO, smoke_protocol

SCRIPT = """
import gc, sys, time
from study_server.server.protocol import load_protocol
from study_server.server.registry import SessionRegistry
from study_server.server.storage import ParticipantStore
from study_server.server.game_loop import AcceleratedClock

protocol = load_protocol(sys.argv[1])
store = ParticipantStore(sys.argv[2])
registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
tracked = len(gc.get_objects())
if sys.argv[3] == "with_session":
    _, token = store.create(protocol)
    session = registry.get(token)
registry.freeze_gc_when_warm()
if sys.argv[3] == "page_first":  # a page opens its link as soon as the server listens
    _, token = store.create(protocol)
    assert not registry._imported.is_set()  # the imports take seconds
    session = registry.get(token)
deadline = time.monotonic() + 300  # the warm-up may build the C++ pass first (~80 s)
while not registry._warmed_up.is_set() and time.monotonic() < deadline:
    time.sleep(0.1)
time.sleep(1.0)  # the freeze follows the warm-up on a thread of its own
print(tracked, gc.get_freeze_count(), len(gc.get_objects()))
registry.close_all()
"""


def _run(tmp_path, case: str) -> tuple[int, int, int]:
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(SCRIPT), str(smoke_protocol(tmp_path)),
         str(tmp_path / "participants"), case],
        capture_output=True, text=True, cwd=REPO, timeout=400,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    tracked, frozen, after = (int(x) for x in out.stdout.split()[-3:])
    return tracked, frozen, after


@pytest.mark.slow
def test_serving_freezes_what_the_imports_made(tmp_path):
    tracked, frozen, after = _run(tmp_path, "no_session")
    assert tracked > 100_000  # torch, viser, rerun...: what each full collection walked
    assert frozen >= tracked  # all of it, and the warm-up's imports too
    assert after < tracked // 20  # what the collector still walks


@pytest.mark.slow
def test_no_freeze_once_a_session_exists(tmp_path):
    """Its cycles would never be collected after its release (flat memory over a long study)."""
    _, frozen, _ = _run(tmp_path, "with_session")
    assert frozen == 0


@pytest.mark.slow
def test_a_page_opened_before_the_freeze_waits_for_it(tmp_path):
    """Pages connect as soon as the port answers: the freeze was skipped, and each full
    collection stopped every game for about 300 ms (``bench --sections load``, 8 participants)."""
    tracked, frozen, _ = _run(tmp_path, "page_first")
    assert frozen >= tracked
