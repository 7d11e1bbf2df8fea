"""Session: the state machine refuses out-of-order events, breaks wait for press_start, the game
loop follows the per-step contract, fine-tuning changes the copilot. Real env, real torch
copilots (fresh random weights saved with the copilot package's own API), real files.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch
from helpers import new_session, play_one, wait_view

from study_server.copilot.agent import Copilot
from study_server.lander.env import N_ACTIONS, OBS_DIM, PAD_OBS_INDEX
from study_server.lander.keys import action_to_mask, keys_to_action
from study_server.server.game_loop import (
    MAX_LAG_S,
    RealClock,
)
from study_server.server.recorder import read_events, read_rrd_steps
from study_server.server.session import (
    ENDED,
    FINETUNE_FAILED_TEXT,
    TRANSITIONS,
    Event,
    Phase,
)
from study_server.server.session.texts import survey_prompt
from study_server.server.survey import SurveyError

# ---------------------------------------------------------------- the state machine


def test_transition_table_is_one_path_from_consent_to_done():
    phase, seen = Phase.CONSENT, []
    for event in (Event.ACCEPT_CONSENT, Event.FINISH_INSTRUCTIONS, Event.PRESS_START):
        phase = TRANSITIONS[(phase, event)]
        seen.append(phase)
    assert TRANSITIONS[(Phase.PLAYING, Event.EPISODE_END)] == Phase.BREAK
    phase = TRANSITIONS[(Phase.PLAYING, Event.LAST_EPISODE_END)]
    for event in (Event.SUBMIT_SURVEY,):
        phase = TRANSITIONS[(phase, event)]
    assert phase == Phase.DONE
    # Only a withdrawal leaves DONE; it ends any phase but PLAYING and the four ends; an abandon
    # or a time-out ends any phase but PLAYING and DONE; nothing leaves an end.
    assert [e for p, e in TRANSITIONS if p == Phase.DONE] == [Event.WITHDRAW]
    ends = {Phase.WITHDRAWN, Phase.ABANDONED, Phase.TIMED_OUT, Phase.SCREENED_OUT}
    assert set(ENDED) == ends
    withdrawable = {p for p, e in TRANSITIONS if e == Event.WITHDRAW}
    assert withdrawable == set(Phase) - {Phase.PLAYING} - ends
    assert all(TRANSITIONS[(p, Event.WITHDRAW)] == Phase.WITHDRAWN for p in withdrawable)
    abandonable = {p for p, e in TRANSITIONS if e == Event.ABANDON}
    assert abandonable == withdrawable - {Phase.DONE}
    assert all(TRANSITIONS[(p, Event.ABANDON)] == Phase.ABANDONED for p in abandonable)
    assert {p for p, e in TRANSITIONS if e == Event.TIME_OUT} == abandonable
    assert all(TRANSITIONS[(p, Event.TIME_OUT)] == Phase.TIMED_OUT for p in abandonable)
    assert not any(p in ends for p, _ in TRANSITIONS)
    # The device check (with the protocol's [device]) leads to consent or ends the session.
    assert TRANSITIONS[(Phase.DEVICE_CHECK, Event.PASS_DEVICE_CHECK)] == Phase.CONSENT
    assert TRANSITIONS[(Phase.DEVICE_CHECK, Event.SCREEN_OUT)] == Phase.SCREENED_OUT
    assert [p for p, e in TRANSITIONS if e in (Event.PASS_DEVICE_CHECK, Event.SCREEN_OUT)] == [
        Phase.DEVICE_CHECK
    ] * 2
    # An aborted episode goes back to a break (and is played again).
    assert TRANSITIONS[(Phase.PLAYING, Event.ABORT_EPISODE)] == Phase.BREAK


def test_out_of_order_events_are_refused(tmp_path):
    s = new_session(tmp_path)
    try:
        assert s.view().phase == Phase.CONSENT
        assert not s.press_start()
        assert not s.finish_instructions()
        assert not s.submit_survey({})
        assert s.view().phase == Phase.CONSENT
        assert s.accept_consent()
        assert not s.accept_consent()  # a double click is harmless
        assert not s.press_start()
        assert s.view().phase == Phase.INSTRUCTIONS
        assert s.finish_instructions()
        v = wait_view(s, lambda v: v.can_start)
        assert (v.phase, v.block_index, v.block_title, v.episode) == (Phase.BREAK, 0, "Practice", 1)
        assert v.copilot_label is None and v.last_outcome is None
        assert not s.accept_consent() and not s.submit_survey({})
        phases = [e["phase"] for e in read_events(s.pdir) if e["type"] == "phase"]
        assert phases == ["consent", "instructions", "break"]
    finally:
        s.close()


def test_break_waits_for_press_start_and_episodes_follow_the_plan(tmp_path):
    s = new_session(tmp_path)
    try:
        s.accept_consent()
        s.finish_instructions()
        play_one(s)
        # The accelerated clock lets the pause pass at once, but nothing starts by itself.
        v = wait_view(s, lambda v: v.can_start)
        s.wait_idle(10)
        time.sleep(0.05)
        assert s.view().phase == Phase.BREAK and len(s.outcomes()) == 1
        assert (v.block_index, v.episode, v.episodes_in_block) == (0, 2, 2)
        assert v.last_outcome == s.outcomes()[0][2]
        play_one(s)
        v = wait_view(s, lambda v: v.can_start)
        first = s.record.order[0]
        assert (v.block_index, v.block_title, v.episode) == (1, "Block 1 of 2", 1)
        assert v.copilot_label == s.record.labels[first] == "A"
        assert first not in v.message and "emp" not in v.message  # neutral names only
    finally:
        s.close()


def test_session_rrd_is_rebuilt_at_each_block_end_not_after_every_episode(tmp_path):
    # A rebuild re-reads every episode so far: after every episode, recording a 125-episode
    # session took 95 s of CPU instead of 13 (bench --sections server), for a file the server
    # never reads.
    s = new_session(tmp_path)
    try:
        s.accept_consent()
        s.finish_instructions()
        session_rrd = s.pdir / "session.rrd"
        play_one(s)  # practice 1 of 2
        s.recorder.flush()  # everything asked of the recorder so far is done
        assert not session_rrd.exists()
        assert (s.pdir / "rrd" / "b0e01a1.rrd").is_file()  # the episode itself is on disk
        play_one(s)  # the practice block's end
        s.recorder.flush()
        assert read_rrd_steps(session_rrd)["episode_key"].unique().tolist() == [
            "b0e01a1", "b0e02a1"
        ]  # fmt: skip
        built = session_rrd.stat().st_mtime_ns
        play_one(s)  # the first copilot episode: no rebuild
        s.recorder.flush()
        assert session_rrd.stat().st_mtime_ns == built
    finally:
        s.close()
    keys = read_rrd_steps(session_rrd)["episode_key"].unique().tolist()
    assert keys == ["b0e01a1", "b0e02a1", "b1e01a1"]  # close rebuilds what is left


def test_pause_and_realtime_rate(tmp_path):
    """Real clock: 50 Hz by deadlines, and press_start during the pause is ignored."""
    s = new_session(tmp_path, clock=RealClock, **{"pause_s = 0.1": "pause_s = 0.5"})
    early = []

    def on_event(kind, payload):
        if kind == "view" and payload.phase == Phase.BREAK and payload.last_outcome and not early:
            early.append(s.press_start())  # the instant the episode ended: still pausing

    try:
        s.accept_consent()
        s.finish_instructions()
        wait_view(s, lambda v: v.can_start)
        s.add_listener(on_event)
        t0 = time.monotonic()
        assert s.press_start()
        v = wait_view(s, lambda v: v.can_start, timeout=30)
        assert time.monotonic() - t0 >= 0.5  # pause_s after the episode's end
        assert early == [False]
        assert v.phase == Phase.BREAK and v.episode == 2
        # Timing checks that hold on a loaded machine too: steps follow absolute deadlines, so
        # none starts early, the typical interval is 20 ms, and a late step is caught up on.
        r = s.loop_stats[-1]
        since = r.step_times - r.step_times[0]
        assert (since >= np.arange(r.steps) / 50 - 1e-3).all()
        assert np.median(np.diff(r.step_times)) == pytest.approx(0.02, abs=0.002)
        if r.reanchors == 0:
            assert since[-1] < (r.steps - 1) / 50 + MAX_LAG_S
    finally:
        s.close()


def test_survey_must_be_complete_and_in_range(tmp_path):
    s = new_session(tmp_path)
    try:
        s.accept_consent()
        s.finish_instructions()
        for _ in range(len(s.plan)):
            play_one(s)
        v = wait_view(s, lambda v: v.phase == Phase.SURVEY)
        ids = [it.id for it in v.survey]
        assert ids[:2] == ["A.control", "A.overrode"] and "prefer" in ids
        answers = {i: 4 for i in ids}
        with pytest.raises(SurveyError) as err:
            s.submit_survey({k: a for k, a in answers.items() if k != "B.improved"})
        assert err.value.missing == ["B.improved"] and "B.improved" in str(err.value)
        with pytest.raises(SurveyError, match="prefer=8"):
            s.submit_survey({**answers, "prefer": 8})
        assert s.view().phase == Phase.SURVEY
        assert s.submit_survey(answers)
        # The survey on disk is the end: nothing more to click (issue 27).
        assert s.view().phase == Phase.DONE
        assert (s.pdir / "survey.json").exists()
    finally:
        s.close()


# ---------------------------------------------------------------- the game loop


def test_action_to_mask_round_trips():
    for a in range(N_ACTIONS):
        assert keys_to_action(action_to_mask(a)) == a


def test_per_step_contract_practice_and_copilot(tmp_path):
    """Practice executes the human's action; with a copilot the human's step-t action is in the
    copilot's step-t observation, and frames and terrain reach the listeners."""
    s = new_session(tmp_path, pilot="sensor")
    got: list = []
    s.add_listener(lambda kind, payload: got.append((kind, payload)))
    try:
        s.accept_consent()
        s.finish_instructions()
        for _ in range(3):  # practice 1, 2 and the first copilot episode
            play_one(s)
        s.wait_idle(30)
        keys = sorted((s.pdir / "transitions").glob("*.npz"))
        assert [k.stem for k in keys] == ["b0e01a1", "b0e02a1", "b1e01a1"]
        with np.load(keys[0]) as z:
            assert (z["executed_action"] == z["human_action"]).all()
            assert "copilot_obs" not in z.files
            n_practice = len(z["human_action"])
        with np.load(keys[2]) as z:
            o = z["copilot_obs"]
            assert o.shape[1] == 129
            assert (o[:, PAD_OBS_INDEX] == 0).all()  # the copilot never sees the pad
            newest = o[:, OBS_DIM : OBS_DIM + N_ACTIONS].argmax(axis=1)
            assert (newest == z["human_action"]).all()  # step t's action at step t
            assert (z["human_action"] == [keys_to_action(m) for m in z["keys"]]).all()
        frames = [p for k, p in got if k == "frame" and p.episode_key == "b0e01a1"]
        assert [f.step for f in frames] == list(range(n_practice + 1))  # + the start pose
        kinds = [k for k, p in got if k in ("terrain", "frame")]
        assert kinds[0] == "terrain"
        terrains = [p for k, p in got if k == "terrain"]
        assert [t.episode_key for t in terrains][:3] == ["b0e01a1", "b0e02a1", "b1e01a1"]
        assert s.terrain() is not None and len(s.terrain().polyline) == 11
    finally:
        s.close()


def test_finetune_changes_the_copilot(tmp_path):
    s = new_session(tmp_path, pilot="sensor")
    try:
        s.accept_consent()
        s.finish_instructions()
        for _ in range(4):  # practice x 2, then both episodes of block 1
            play_one(s)
        s.wait_idle(30)
        events = read_events(s.pdir)
        ft = [e for e in events if e["type"] == "finetune"]
        ends = [e for e in events if e["type"] == "episode_end" and e["block"] == 1]
        assert len(ft) == 2 and ft[0]["updates"] > 0
        assert ft[0]["checkpoint_sha256"] != ft[0]["previous_sha256"] == ends[0]["copilot_sha256"]
        assert ends[1]["copilot_sha256"] == ft[0]["checkpoint_sha256"]  # ran with new weights
        cond = s.record.order[0]
        assert ft[0]["checkpoint"] == f"checkpoints/{cond}_b1e01a1.pt"
        before = Copilot.load(s.protocol.conditions[cond].checkpoint, seed=0)
        after = Copilot.load(s.pdir / ft[0]["checkpoint"], seed=0)
        assert after.sha256 == ft[0]["checkpoint_sha256"]
        with np.load(s.pdir / "transitions" / "b1e01a1.npz") as z:
            obs = torch.as_tensor(z["copilot_obs"])
        with torch.no_grad():
            assert not torch.allclose(before.learner.q(obs), after.learner.q(obs))
    finally:
        s.close()


def test_close_mid_episode_records_the_lost_attempt(tmp_path):
    s = new_session(tmp_path, clock=RealClock)
    s.accept_consent()
    s.finish_instructions()
    wait_view(s, lambda v: v.can_start)
    playing = threading.Event()
    s.add_listener(lambda kind, p: kind == "frame" and p.step >= 5 and playing.set())
    assert s.press_start()
    assert playing.wait(30)  # a few steps into the 60-step (1.2 s) episode
    closer = threading.Thread(target=s.close)
    closer.start()
    closer.join(10)
    events = read_events(s.pdir)
    aborted = [e for e in events if e["type"] == "episode_aborted"]
    assert len(aborted) == 1 and aborted[0]["episode_key"] == "b0e01a1"
    assert aborted[0]["reason"] == "closed" and 0 < aborted[0]["steps"] < 60
    assert not any(e["type"] == "episode_end" for e in events)


def test_a_failing_finetune_is_recorded_and_the_session_goes_on(tmp_path, monkeypatch):
    """A fine-tune that raises never leaves the page waiting: an error event with the
    traceback's last line, a notice on the break page, and the next episode flies the last good
    copilot, whose replay buffer still holds the episode the failed fine-tune was given."""
    calls = {"n": 0}
    real = Copilot.finetune

    def failing_once(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("injected: the disk is on fire")
        return real(self, *a, **kw)

    monkeypatch.setattr(Copilot, "finetune", failing_once)
    s = new_session(tmp_path, pilot="sensor")
    try:
        s.accept_consent()
        s.finish_instructions()
        for _ in range(3):  # practice x 2, then block 1's first episode (its fine-tune fails)
            play_one(s)
        v = wait_view(s, lambda v: v.can_start)
        assert v.message == FINETUNE_FAILED_TEXT and not v.failed
        play_one(s)  # block 1's second episode, with the last good (= the protocol's) weights
        s.wait_idle(30)
        events = read_events(s.pdir)
        (err,) = [e for e in events if e["type"] == "error"]
        assert err["where"] == "finetune" and err["episode_key"] == "b1e01a1"
        assert err["message"] == "RuntimeError: injected: the disk is on fire"
        assert "last good checkpoint" in err["recovery"]
        starts = [e for e in events if e["type"] == "episode_start" and e["block"] == 1]
        assert starts[1]["copilot_sha256"] == starts[0]["copilot_sha256"]
        (ft,) = [e for e in events if e["type"] == "finetune"]
        ends = [e for e in events if e["type"] == "episode_end" and e["block"] == 1]
        assert ft["episode_key"] == "b1e02a1" and ft["updates"] > 0
        assert ft["buffer"] == ends[0]["steps"] + ends[1]["steps"]
        assert s.view().message == ""  # the notice goes with the next good fine-tune
        assert s.error is None
    finally:
        s.close()


def test_survey_instructions_follow_the_protocol_scale(tmp_path):
    s = new_session(
        tmp_path, **{"scale = 7": "scale = 5", '"strongly agree"]': '"agree completely"]'}
    )
    try:
        assert s.survey_items[0].scale == 5
        assert survey_prompt(s.survey_items) == (
            "Please answer every question (1 = strongly disagree, 5 = agree completely)."
        )
    finally:
        s.close()


def test_each_session_records_the_code_version_that_runs_it(tmp_path):
    from study_server.provenance import code_version

    s = new_session(tmp_path)
    try:
        opened = [e for e in read_events(s.pdir) if e["type"] == "session_open"]
        assert [e["code_version"] for e in opened] == [code_version()]
    finally:
        s.close()
