"""Withdrawal: `participant withdraw` while the server records the participant (the live session
ends by itself and records why), after the episode being played, with data deletion, and what
every reader (registry, list, analysis) makes of a withdrawn participant."""

from __future__ import annotations

import subprocess
import sys

import pytest
from helpers import REPO, full_pilot, ready_to_play, smoke_protocol, wait_view

from study_server.copilot.full_pilot import make_pilot
from study_server.evaluation.load import load_dataset
from study_server.experimenter.commands import format_participants
from study_server.server.game_loop import AcceleratedClock, PilotKeys, RealClock
from study_server.server.participant_folder import ParticipantBusy, ParticipantWithdrawn
from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_events
from study_server.server.registry import SessionRegistry
from study_server.server.session import WITHDRAWN_TEXT, Phase
from study_server.server.storage import ParticipantStore, SessionLock


def live(tmp_path, clock=AcceleratedClock):
    protocol = load_protocol(smoke_protocol(tmp_path))
    store = ParticipantStore(tmp_path / "participants")
    record, token = store.create(protocol)
    registry = SessionRegistry(store, protocol, clock_factory=clock)
    session = registry.get(token, keys=PilotKeys(make_pilot("noop", full_pilot(tmp_path), seed=0)))
    return store, registry, session, record.id, token


def test_withdraw_a_live_session_then_delete_its_data(tmp_path):
    store, registry, s, pid, token = live(tmp_path)
    pdir = store.dir(pid)
    try:
        ready_to_play(s)
        with pytest.raises(ParticipantBusy):  # the live session holds the participant
            SessionLock(pdir)
        store.withdraw(pid, reason="asked to stop")  # from outside, the server running
        v = wait_view(s, lambda v: v.phase == Phase.WITHDRAWN, timeout=10)
        assert v.message == WITHDRAWN_TEXT and not v.can_start
        assert not s.press_start()
        events = read_events(pdir)
        w = next(e for e in events if e["type"] == "withdrawn")
        assert (w["reason"], w["by"]) == ("asked to stop", "experimenter")
        assert events[-1]["type"] == "phase" and events[-1]["phase"] == "withdrawn"
        # The session let go of the participant: a lock is free within a second or two.
        SessionLock(pdir, wait_s=5).release()
        assert store.status(pid) == "withdrawn"
        with pytest.raises(ParticipantWithdrawn):
            registry.get(token)
        assert registry.live() == []

        marker = store.withdraw(pid, delete_data=True, wait_s=5)
    finally:
        registry.close_all()
    assert set(marker["data_deleted"]) == {"events.jsonl", "rrd", "transitions"}
    assert marker["reason"] == "asked to stop"  # the first reason stays
    left = sorted(p.name for p in pdir.iterdir())
    assert left == [".session.lock", "participant.json", "protocol.toml", "withdrawn.json"]
    assert store.load(pid).id == pid  # the order stays for counterbalancing
    # A fresh server never builds a session (nor a new log) for them.
    fresh = SessionRegistry(store, load_protocol(pdir / "protocol.toml", root=tmp_path))
    with pytest.raises(ParticipantWithdrawn):
        fresh.get(token)
    assert not (pdir / "events.jsonl").exists()
    assert "| withdrawn |" in format_participants(store.root)
    data = load_dataset(store.root)
    assert [(e.pid, e.kind) for e in data.excluded] == [(pid, "withdrawn")]
    assert "asked to stop" in data.excluded[0].reason


def test_withdraw_mid_episode_ends_the_episode_first(tmp_path):
    store, registry, s, pid, token = live(tmp_path, clock=RealClock)  # 60 steps: 1.2 s of play
    try:
        ready_to_play(s)
        assert s.press_start()
        wait_view(s, lambda v: v.phase == Phase.PLAYING)
        store.withdraw(pid)
        with pytest.raises(ParticipantWithdrawn):  # a reload now: refused, the episode goes on
            registry.get(token)
        assert registry.live() == [s] and s.view().phase == Phase.PLAYING
        wait_view(s, lambda v: v.phase == Phase.WITHDRAWN, timeout=10)
    finally:
        registry.close_all()
    types = [e["type"] for e in read_events(store.dir(pid))]
    # The episode ran to its end and was recorded whole; nothing was aborted.
    assert "episode_aborted" not in types
    assert types.index("episode_end") < types.index("withdrawn")
    assert (store.dir(pid) / "rrd" / "b0e01a1.rrd").exists()


def test_delete_waits_for_the_session_and_refuses_when_it_cannot(tmp_path):
    store, registry, s, pid, _ = live(tmp_path)
    try:
        # CONSENT: the session is idle, sees the marker within a second and lets go.
        marker = store.withdraw(pid, delete_data=True, wait_s=10)
        assert "events.jsonl" in marker["data_deleted"]
    finally:
        registry.close_all()

    # A lock nobody releases (a stuck server): the participant is withdrawn, nothing deleted.
    store2, registry2, s2, pid2, _ = live(tmp_path / "b")
    try:
        s2.close()  # its own lock gone, the folder intact
        held = SessionLock(store2.dir(pid2))
        with pytest.raises(ParticipantBusy):
            store2.withdraw(pid2, delete_data=True, wait_s=0.2)
        held.release()
        assert store2.status(pid2) == "withdrawn"
        assert (store2.dir(pid2) / "events.jsonl").exists()
    finally:
        registry2.close_all()


@pytest.mark.slow
def test_withdraw_command_line(tmp_path):
    protocol = load_protocol(smoke_protocol(tmp_path))
    store = ParticipantStore(tmp_path / "participants")
    record, _ = store.create(protocol)
    base = [sys.executable, "-m", "study_server.cli", "participant", "withdraw"]
    data = ["--data", str(store.root)]
    run = subprocess.run([*base, "--id", "P099", *data], cwd=REPO, capture_output=True, text=True)
    assert run.returncode != 0 and "no participant P099" in run.stderr
    run = subprocess.run(
        [*base, "--id", record.id, "--reason", "changed mind", "--delete-data", *data],
        cwd=REPO, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert f"{record.id} withdrawn; deleted: events.jsonl" in run.stdout
    assert store.withdrawal(record.id)["reason"] == "changed mind"
