"""No thread outlives its participant: several bots in one process (as the example-report script
runs them) leave the process with the threads it had after the first one.

The leak this guards against was native, not Python: every rerun ``RecordingStream`` (one per
episode file, per session.rrd rebuild, plus one per blueprint) kept a batcher and a sink thread
for the life of the process, so ``threading.active_count()`` alone never saw it; the OS's list of
the process's threads (``/proc/self/task``) does.
"""

from __future__ import annotations

import faulthandler
import sys
import threading
import time

import numpy as np
import pytest
from helpers import os_threads

from study_server.copilot.full_pilot import make_pilot
from study_server.evaluation.synthetic import full_pilot_checkpoint, protocol_root
from study_server.experimenter.bot import BotConfig, drive, run_bot
from study_server.server.game_loop import AcceleratedClock, PilotKeys
from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_rrd_steps
from study_server.server.registry import SessionRegistry
from study_server.server.storage import ParticipantStore

RERUN_THREADS = ("RecordingStream", "ChunkBatcher")  # name prefixes of a stream's threads
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def settled(want_python: int, want_os: int | None, timeout: float = 20.0) -> tuple[int, int]:
    """(Python, OS) thread counts once short-lived helpers (the registry's torch warm-up, threads
    that have left ``threading``'s list but not yet exited) are gone, or at ``timeout``.

    ``want_os`` None: wait until the OS count has not changed for a second (the baseline).
    """
    deadline = time.monotonic() + timeout
    last, since = -1, time.monotonic()
    while time.monotonic() < deadline:
        py, n = threading.active_count(), sum(os_threads().values())
        if n != last:
            last, since = n, time.monotonic()
        stable = time.monotonic() - since >= 1.0
        if py <= want_python and (n <= want_os if want_os is not None else stable):
            break
        time.sleep(0.05)
    return threading.active_count(), sum(os_threads().values())


def rerun_threads() -> dict[str, int]:
    return {k: c for k, c in os_threads().items() if k.startswith(RERUN_THREADS)}


def no_rerun_threads_but(start: dict[str, int], timeout: float = 20.0) -> None:
    """Wait until no more of rerun's stream threads run than ``start`` counted (a stream that an
    earlier test in this process closed may still be ending: under pytest-xdist the tests
    before differ, and CI once saw one), and fail naming them if they do not go."""
    deadline = time.monotonic() + timeout
    while True:
        now = rerun_threads()
        if all(c <= start.get(k, 0) for k, c in now.items()):
            return
        assert time.monotonic() < deadline, (now, start)
        time.sleep(0.05)


@linux_only
def test_bots_in_one_process_leave_no_threads(tmp_path):
    protocol = protocol_root(tmp_path / "repo", trained=False)
    pilot = full_pilot_checkpoint(tmp_path)
    python_start = threading.active_count()
    rerun_start = rerun_threads()
    after = []
    for seed in range(3):
        result = run_bot(
            BotConfig(
                pilot="laggy", protocol=str(protocol), data=str(tmp_path / "participants"),
                seed=seed, full_pilot=str(pilot),
            )
        )  # fmt: skip
        assert len(result.outcomes) == 6
        py, n = settled(python_start, after[0] if after else None)
        assert py == python_start, [t.name for t in threading.enumerate()]
        # Nothing of rerun's per-stream machinery survives a closed recorder ...
        no_rerun_threads_but(rerun_start)
        after.append(n)
    # ... and the first bot's total (which includes the fixed pools: torch's, rerun's runtime,
    # the allocator's) is where the process stays.
    assert after[1] == after[0] and after[2] == after[0], (after, dict(os_threads()))


@pytest.mark.slow
@linux_only
def test_concurrent_sessions_finish_and_leave_no_rerun_threads(tmp_path):
    # Four participants playing at once in one process, as on the study server. Releasing
    # rerun's streams while another thread created one deadlocked the whole process (the GIL
    # included) about once in five such rounds before the recorders shared one gate.
    protocol = load_protocol(protocol_root(tmp_path / "repo", trained=False))
    pilot = full_pilot_checkpoint(tmp_path)
    store = ParticipantStore(tmp_path / "participants")
    python_start = threading.active_count()
    rerun_start = rerun_threads()
    faulthandler.dump_traceback_later(300, exit=True)  # a deadlock holds the GIL: no other way
    try:
        for _ in range(3):
            registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
            sessions = []
            for i in range(4):
                _, token = store.create(protocol)
                keys = PilotKeys(make_pilot("laggy", str(pilot), i))
                sessions.append(registry.get(token, keys=keys))
            players = [
                threading.Thread(target=drive, args=(s, np.random.default_rng(i), 120.0))
                for i, s in enumerate(sessions)
            ]
            for t in players:
                t.start()
            for t in players:
                t.join(150)
            assert not any(t.is_alive() for t in players)
            registry.close_all()
            for s in sessions:
                assert len(s.outcomes()) == 6
                assert len(read_rrd_steps(store.dir(s.participant_id) / "session.rrd")) > 0
            no_rerun_threads_but(rerun_start)
        assert settled(python_start, None)[0] == python_start
    finally:
        faulthandler.cancel_dump_traceback_later()
