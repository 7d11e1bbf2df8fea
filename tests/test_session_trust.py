"""Session rules for data one can trust, without a browser (the session's own API, as the page
calls it; the real-browser versions are in test_browser_trust.py): an aborted episode is
replayed and feeds nothing, a break starts only after its page was reported on screen, idle
sessions end as abandoned (a break) or timed out (the session), last_seen reaches the log.
"""

from __future__ import annotations

import time

import pytest
from helpers import new_session, play_one, ready_to_play, wait_view

from study_server.evaluation.load import load_dataset
from study_server.server.game_loop import RealClock
from study_server.server.live_status import StatusBoard
from study_server.server.page_quality import FIELDS
from study_server.server.participant_folder import ParticipantAbandoned, ParticipantTimedOut
from study_server.server.recorder import read_events
from study_server.server.registry import SessionRegistry
from study_server.server.session import ABANDONED_TEXT, TIMED_OUT_TEXT, Phase
from study_server.server.session import limits as session_limits
from study_server.server.session.reading import read_log
from study_server.server.session.texts import restart_text
from study_server.server.storage import (
    ParticipantStore,
    SessionLock,
    choose_order,
    participant_status,
)


def events_of(pdir, kind):
    return [e for e in read_events(pdir) if e["type"] == kind]


def test_an_aborted_episode_is_replayed_and_feeds_no_copilot(tmp_path):
    s = new_session(tmp_path, pilot="sensor")
    key = "b1e01a1"
    s.add_listener(
        lambda kind, f: kind == "frame" and f.episode_key == key and f.step == 5
        and s.abort_episode("hidden")
    )  # fmt: skip
    try:
        ready_to_play(s)
        play_one(s)
        play_one(s)  # practice done
        wait_view(s, lambda v: v.can_start and v.block_index == 1)
        assert s.press_start()
        v = wait_view(s, lambda v: v.phase == Phase.BREAK and v.message)
        assert v.message == restart_text("hidden") and "hidden" in v.message
        assert (v.block_index, v.episode, v.last_outcome) == (1, 1, None)
        wait_view(s, lambda v: v.can_start)  # the replay is prepared
        assert s.terrain().episode_key == "b1e01a2"
        (a,) = events_of(s.pdir, "episode_aborted")
        assert (a["episode_key"], a["reason"], a["steps"]) == (key, "hidden", 5)
        assert all(a[f] is None for f in FIELDS)  # no page measured anything
        assert not events_of(s.pdir, "finetune")  # the aborted attempt trained nothing
        assert len(s.outcomes()) == 2
        s.wait_idle(10)
        assert len((s.pdir / "rrd" / f"{key}.aborted.jsonl").read_text().splitlines()) == 5
        play_one(s)  # attempt 2
        s.wait_idle(30)
        ends = [e for e in events_of(s.pdir, "episode_end") if e["block"] == 1]
        assert [e["episode_key"] for e in ends] == ["b1e01a2"]
        assert [b for b, _, _ in s.outcomes()] == [0, 0, 1]
        (ft,) = events_of(s.pdir, "finetune")
        assert ft["episode_key"] == "b1e01a2" and ft["buffer"] == ends[0]["steps"]
        starts = {e["episode_key"]: e for e in events_of(s.pdir, "episode_start")}
        assert starts["b1e01a2"]["seed"] == starts[key]["seed"]
        phases = [(e["phase"], e["by"]) for e in events_of(s.pdir, "phase")]
        assert ("break", "abort_episode") in phases
    finally:
        s.close()


def test_a_page_gone_names_the_abort_over_hidden(tmp_path):
    """A closing tab is hidden a moment before its connection goes: the abort says detached."""
    s = new_session(tmp_path)
    s.add_listener(
        lambda kind, f: kind == "frame" and f.step == 3
        and (s.abort_episode("hidden"), s.abort_episode("detached"), s.abort_episode("blurred"))
    )  # fmt: skip
    try:
        ready_to_play(s)
        assert s.press_start()
        wait_view(s, lambda v: v.phase == Phase.BREAK and v.message)
        (a,) = events_of(s.pdir, "episode_aborted")
        assert a["reason"] == "detached"
    finally:
        s.close()


def test_a_break_starts_only_after_its_page_was_on_screen(tmp_path):
    """The pause runs from the page's report, not from the break's beginning; a key from
    before the report, or one held since before it at a block's start, starts nothing."""
    s = new_session(tmp_path, clock=RealClock, **{"pause_s = 0.1": "pause_s = 0.5"})
    try:
        s.accept_consent()
        s.finish_instructions()
        s.wait_idle(30)
        time.sleep(0.6)  # longer than the pause: before, the break could start by now
        v = s.view()
        assert v.phase == Phase.BREAK and not v.break_shown and not v.can_start
        assert not s.press_start()
        assert not s.break_shown(v.break_id + 1)  # another break's report
        t0 = time.monotonic()
        assert s.break_shown(v.break_id)
        assert not s.break_shown(v.break_id)  # the first report counts
        v = wait_view(s, lambda v: v.can_start, page=False)
        assert time.monotonic() - t0 >= 0.5
        assert not s.press_start(break_id=v.break_id - 1)  # typed before this page showed
        assert not s.press_start(deliberate=False)  # the practice block's first episode
        assert s.press_start(break_id=v.break_id)
        v = wait_view(s, lambda v: v.phase == Phase.BREAK and v.episode == 2, page=False)
        assert v.break_id == 2 and not v.can_start
        s.break_shown(v.break_id)
        wait_view(s, lambda v: v.can_start, page=False)
        assert s.press_start(deliberate=False)  # within a block a held key may start
        starts = events_of(s.pdir, "episode_start")
        assert starts[0]["break_s"] >= starts[0]["break_shown_s"] + 0.5
        assert starts[0]["break_shown_s"] >= 0.6
    finally:
        s.close()


@pytest.mark.parametrize(
    ("limit", "reason", "phase", "end", "text", "refused"),
    [
        ("max_break_s = 1.0", "break_limit", "break", Phase.ABANDONED, ABANDONED_TEXT,
         ParticipantAbandoned),
        ("max_session_s = 1.0", "session_limit", "", Phase.TIMED_OUT, TIMED_OUT_TEXT,
         ParticipantTimedOut),
    ],
)  # fmt: skip
def test_idle_past_a_limit_ends_the_session(tmp_path, limit, reason, phase, end, text, refused):
    """A break past max_break_s ends as abandoned; a session past max_session_s (the study's
    maximum time) as timed_out, in the log, the status, the page and after a restart."""
    s = new_session(tmp_path, clock=RealClock, **{"pause_s = 0.1": f"pause_s = 0.1\n{limit}"})
    store = ParticipantStore(s.pdir.parent)
    try:
        if phase == "break":
            s.accept_consent()
            s.finish_instructions()
        v = wait_view(s, lambda v: v.phase == end, timeout=15, page=False)
        assert v.message == text and not v.can_start
        (ev,) = events_of(s.pdir, end.value)
        assert ev["reason"] == reason and ev["limit_s"] == 1.0 and ev["elapsed_s"] >= 1.0
        assert ev["phase"] == (phase or "consent")
        assert events_of(s.pdir, "phase")[-1]["phase"] == end.value
        s.wait_idle(10)
        SessionLock(s.pdir).release()  # the participant was let go
        assert not s.accept_consent() and not s.break_shown() and not s.press_start()
        assert participant_status(s.pdir, read_events(s.pdir)) == end.value
        assert store.status(s.participant_id) == end.value
        assert read_log(read_events(s.pdir), (), time.time()).status == end.value
    finally:
        s.close()
    # No session is built for them again, also by a new server reading events.jsonl.
    registry = SessionRegistry(store, s.protocol)
    with pytest.raises(refused):
        registry.session_for(s.record)
    # The monitor lists them as ended today; analyze excludes them with the limit.
    active, today = StatusBoard(registry).refresh()
    assert not active and [(t.participant_id, t.phase) for t in today] == [(s.participant_id, end)]
    (excluded,) = load_dataset(store.root).excluded
    assert excluded.kind == end.value and "> 1.0 s" in excluded.reason
    # Counterbalancing ignores them as it ignores a withdrawn participant: they never complete.
    for number in (3, 4):
        for status in (end.value, "withdrawn"):
            others = [(s.record.order, status)]
            assert choose_order(s.protocol, number, others) == choose_order(s.protocol, number, [])


def test_last_seen_reaches_the_log_without_a_line_per_message(tmp_path, monkeypatch):
    monkeypatch.setattr(session_limits, "HEARTBEAT_S", 0.0)
    s = new_session(tmp_path, clock=RealClock)
    try:
        before = time.time()
        for _ in range(100):
            s.seen()
        wait_view(s, lambda v: events_of(s.pdir, "heartbeat"), timeout=10, page=False)
        beats = events_of(s.pdir, "heartbeat")
        assert len(beats) == 1 and beats[0]["last_seen"] >= before - 0.01
        time.sleep(2.5)  # idle polls without new messages write nothing more
        assert len(events_of(s.pdir, "heartbeat")) == 1
        s.seen()
        s.accept_consent()
        (phase,) = [e for e in events_of(s.pdir, "phase") if e["phase"] == "instructions"]
        assert phase["last_seen"] >= beats[0]["last_seen"]
    finally:
        s.close()
