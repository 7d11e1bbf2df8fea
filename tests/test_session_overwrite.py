"""Nothing already recorded is ever overwritten (issue 31): a log cut at a line boundary (or
restored from an older backup) no longer ends an episode whose files are on disk; the replay
gets a new attempt number, and ``verify`` keeps reporting the files the log does not end."""

from __future__ import annotations

import hashlib

from helpers import new_session, play_one, ready_to_play, wait_view

from study_server.experimenter.verify import verify_store
from study_server.server.game_loop import AcceleratedClock
from study_server.server.recorder import read_events
from study_server.server.session import Phase, Session


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_log_cut_before_an_episode_never_overwrites_its_files(tmp_path):
    s = new_session(tmp_path)
    ready_to_play(s)
    play_one(s)
    s.wait_idle(60)
    pdir, record, protocol, keys = s.pdir, s.record, s.protocol, s.keys
    s.close()
    files = [pdir / "rrd" / "b0e01a1.rrd", pdir / "transitions" / "b0e01a1.npz"]
    before = {p: _sha(p) for p in files}
    log = pdir / "events.jsonl"
    lines = log.read_text(encoding="utf-8").splitlines(keepends=True)
    cut = next(i for i, line in enumerate(lines) if '"type": "episode_start"' in line)
    log.write_text("".join(lines[:cut]), encoding="utf-8")  # as a backup from before it

    again = Session(pdir, record, protocol, clock=AcceleratedClock(), keys=keys)
    try:
        wait_view(again, lambda v: v.phase == Phase.BREAK and v.can_start)
        play_one(again)
        again.wait_idle(60)
    finally:
        again.close()
    ends = [e for e in read_events(pdir) if e["type"] == "episode_end"]
    assert [e["episode_key"] for e in ends] == ["b0e01a2"]  # the same episode, a new attempt
    assert {p: _sha(p) for p in files} == before  # what was on disk is as it was
    problems, _ = verify_store(pdir.parent)
    said = [str(p) for p in problems]
    assert any("b0e01a1.rrd" in line for line in said), said
