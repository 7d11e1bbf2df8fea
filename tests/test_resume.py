"""Resume: a bot killed (SIGKILL) mid-episode continues from disk in a fresh Session; completed
episodes stay intact and the interrupted one is replayed as attempt 2 with the restored copilot.
Also: a crash between an episode's end and its fine-tune, and the registry's token lookup."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, full_pilot, play_one, smoke_protocol, wait_event, wait_view

from study_server.copilot.full_pilot import make_pilot
from study_server.experimenter.bot import drive
from study_server.experimenter.commands import export_rows
from study_server.server.game_loop import AcceleratedClock, PilotKeys
from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_events, read_rrd_steps
from study_server.server.registry import SessionRegistry
from study_server.server.session import Phase
from study_server.server.storage import ParticipantStore


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def resume(data: Path, protocol_path: Path, pid: str, pilot: str, fp: Path):
    store = ParticipantStore(data)
    registry = SessionRegistry(store, load_protocol(protocol_path), clock_factory=AcceleratedClock)
    keys = PilotKeys(make_pilot(pilot, fp, seed=1))
    return registry, registry.session_for(store.load(pid), keys=keys)


@pytest.mark.slow
def test_sigkill_mid_episode_then_resume(tmp_path):
    protocol_path = smoke_protocol(tmp_path)
    fp = full_pilot(tmp_path)
    data = tmp_path / "participants"
    # `python -m study_server.experimenter.bot` is `study-server bot` without loading every
    # other command.
    cmd = [
        sys.executable, "-m", "study_server.experimenter.bot", "--pilot", "laggy", "--realtime",
        "--protocol", str(protocol_path), "--data", str(data), "--full-pilot", str(fp),
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    pdir = data / "P001"
    try:
        # Second episode of block 1: the copilot has been fine-tuned once, its buffer is not empty.
        wait_event(pdir, lambda e: e.get("episode_key") == "b1e02a1", proc)
        time.sleep(0.5)  # 60 steps take 1.2 s at 50 Hz: we are mid-episode
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    before = read_events(pdir)
    assert before[-1]["type"] == "episode_start" and before[-1]["episode_key"] == "b1e02a1"
    done_before = [e for e in before if e["type"] == "episode_end"]
    assert [e["episode_key"] for e in done_before] == ["b0e01a1", "b0e02a1", "b1e01a1"]
    files = {e["episode_key"]: (sha256(pdir / e["rrd"]), sha256(pdir / e["transitions"]))
             for e in done_before}  # fmt: skip
    ft_before = [e for e in before if e["type"] == "finetune"]
    assert [e["episode_key"] for e in ft_before] == ["b1e01a1"]

    registry, s = resume(data, protocol_path, "P001", "laggy", fp)
    try:
        v = wait_view(s, lambda v: v.can_start)
        assert (v.phase, v.block_index, v.episode) == (Phase.BREAK, 1, 2)  # the same episode
        assert s.terrain().episode_key == "b1e02a2"
        drive(s, np.random.default_rng(0), timeout_s=120)
        s.wait_idle(30)
    finally:
        registry.close_all()

    events = read_events(pdir)
    assert events[: len(before)] == before  # the log was only appended to
    aborted = [e for e in events if e["type"] == "episode_aborted"]
    assert len(aborted) == 1
    assert (aborted[0]["episode_key"], aborted[0]["reason"]) == ("b1e02a1", "server_restart")
    starts = {e["episode_key"]: e for e in events if e["type"] == "episode_start"}
    assert starts["b1e02a2"]["attempt"] == 2
    assert starts["b1e02a2"]["seed"] == starts["b1e02a1"]["seed"]  # the same terrain again
    ends = [e for e in events if e["type"] == "episode_end"]
    keys = [e["episode_key"] for e in ends]
    assert keys == ["b0e01a1", "b0e02a1", "b1e01a1", "b1e02a2", "b2e01a1", "b2e02a1"]
    for key, (rrd_sha, tr_sha) in files.items():  # completed episodes untouched
        e = next(e for e in ends if e["episode_key"] == key)
        assert (sha256(pdir / e["rrd"]), sha256(pdir / e["transitions"])) == (rrd_sha, tr_sha)
    # The replay ran with the restored copilot, whose buffer held the earlier episode.
    replay = ends[3]
    assert replay["copilot_sha256"] == ft_before[0]["checkpoint_sha256"]
    ft = next(e for e in events if e["type"] == "finetune" and e["episode_key"] == "b1e02a2")
    assert ft["buffer"] == ends[2]["steps"] + replay["steps"]
    # Files agree: events, recording and export.
    df = read_rrd_steps(pdir / "session.rrd")
    assert list(df.groupby("episode_key", sort=False).size().index) == keys
    assert [r["episode_key"] for r in export_rows(data)] == keys
    assert (pdir / "rrd" / "b1e02a1.aborted.jsonl").exists()  # the lost steps are kept aside
    assert ParticipantStore(data).status("P001") == "done"


@pytest.mark.slow
def test_crash_before_finetune_reruns_it(tmp_path):
    """Cut the log right after an episode_end (what a kill during fine-tuning leaves): the
    fine-tune is run again before the next episode can start."""
    protocol_path = smoke_protocol(tmp_path)
    fp = full_pilot(tmp_path)
    data = tmp_path / "participants"
    pdir = play_new(data, protocol_path, fp, episodes=3)
    lines = (pdir / "events.jsonl").read_text().splitlines(keepends=True)
    cut = max(i for i, line in enumerate(lines) if '"episode_end"' in line)
    assert '"finetune"' in "".join(lines[cut + 1 :])
    (pdir / "events.jsonl").write_text("".join(lines[: cut + 1]))

    registry, s = resume(data, protocol_path, "P001", "noop", fp)
    try:
        v = wait_view(s, lambda v: v.can_start)
        assert (v.block_index, v.episode) == (1, 2)
        events = read_events(pdir)
        ft = [e for e in events if e["type"] == "finetune"]
        assert [e["episode_key"] for e in ft] == ["b1e01a1"]
        first = s.protocol.conditions[s.record.order[0]]
        assert ft[0]["previous_sha256"] == sha256(first.checkpoint)
        assert not any(e["type"] == "episode_aborted" for e in events)
    finally:
        registry.close_all()


@pytest.mark.slow
def test_rerun_finetune_after_a_crash_is_bit_identical(tmp_path):
    """A kill during a condition's second fine-tune: the rerun after the restart writes the very
    checkpoint and learner state the killed run wrote (weights, target, Adam, update count and
    sampler all restored). A folder from before learner states resumes too, with a fresh Adam,
    and then trains to other weights: the comparison has teeth."""
    budget = "finetune_budget_s = 0.2"
    protocol_path = smoke_protocol(tmp_path, **{budget: "finetune_budget_s = 60"})
    fp = full_pilot(tmp_path)
    data = tmp_path / "participants"
    pdir = play_new(data, protocol_path, fp, episodes=4)  # practice x 2, first condition x 2
    log = pdir / "events.jsonl"
    lines = log.read_text().splitlines(keepends=True)
    ft = [e for e in read_events(pdir) if e["type"] == "finetune"]
    assert [e["episode_key"] for e in ft] == ["b1e01a1", "b1e02a1"]
    assert all(e["updates"] == e["requested_updates"] for e in ft)  # no budget cut: comparable
    killed = ft[1]
    cut = max(i for i, line in enumerate(lines) if '"type": "episode_end"' in line)
    assert '"b1e02a1"' in lines[cut] and '"finetune"' in "".join(lines[cut + 1 :])

    def rerun(prefix: list[str]) -> dict:
        log.write_text("".join(prefix))
        registry, s = resume(data, protocol_path, "P001", "noop", fp)
        try:
            wait_view(s, lambda v: v.can_start)
        finally:
            registry.close_all()
        return [e for e in read_events(pdir) if e["type"] == "finetune"][-1]

    again = rerun(lines[: cut + 1])
    assert again["episode_key"] == "b1e02a1"
    assert again["previous_sha256"] == ft[0]["checkpoint_sha256"]
    assert again["checkpoint_sha256"] == killed["checkpoint_sha256"]
    assert again["learner_state_sha256"] == killed["learner_state_sha256"]
    assert again["loss"] == killed["loss"]

    # The same folder as an older server wrote it: no learner state in the first fine-tune.
    old = [
        line.replace(f', "learner_state": "{ft[0]["learner_state"]}"', "")
        if '"finetune"' in line else line
        for line in lines[: cut + 1]
    ]  # fmt: skip
    assert sum('"learner_state"' in line for line in old) == 0
    fresh = rerun(old)
    assert fresh["previous_sha256"] == ft[0]["checkpoint_sha256"]
    assert fresh["checkpoint_sha256"] != killed["checkpoint_sha256"]


def play_new(data: Path, protocol_path: Path, fp: Path, episodes: int) -> Path:
    """A new participant (noop keys) through consent and ``episodes`` episodes; their folder."""
    registry, s = resume_new(data, protocol_path, fp)
    try:
        s.accept_consent()
        s.finish_instructions()
        for _ in range(episodes):
            play_one(s)
        s.wait_idle(30)
    finally:
        registry.close_all()
    return data / s.participant_id


def resume_new(data: Path, protocol_path: Path, fp: Path):
    protocol = load_protocol(protocol_path)
    store = ParticipantStore(data)
    _, token = store.create(protocol)
    registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
    return registry, registry.get(token, keys=PilotKeys(make_pilot("noop", fp, seed=0)))


def test_registry_one_session_per_token_and_rebuild_from_disk(tmp_path):
    protocol = load_protocol(smoke_protocol(tmp_path))
    store = ParticipantStore(tmp_path / "participants")
    rec, token = store.create(protocol)
    registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
    try:
        assert registry.get("not-a-token") is None
        assert registry.get("") is None
        s = registry.get(token)
        assert registry.get(token) is s  # a page reload finds the same Session
        s.accept_consent()
    finally:
        registry.close_all()
    fresh = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
    try:
        s2 = fresh.get(token)
        assert s2 is not s and s2.view().phase == Phase.INSTRUCTIONS
    finally:
        fresh.close_all()


def test_a_released_session_reopened_by_its_link_resumes_where_it_was(tmp_path):
    """No page for ``release_after_s`` in a copilot block's break: the registry lets the session
    go (copilots, threads); the participant's link rebuilds it from disk in the same break (the
    same episode and attempt, nothing aborted) with the copilot exactly as it was: every later
    episode and fine-tune is bit-identical to a run never released."""
    # No time budget cuts a fine-tune short: both runs do every update, comparably.
    protocol_path = smoke_protocol(
        tmp_path, **{"finetune_budget_s = 0.2": "finetune_budget_s = 60"}
    )
    fp = full_pilot(tmp_path)

    def run(data: Path, release: bool) -> tuple[Path, list]:
        protocol = load_protocol(protocol_path)
        store = ParticipantStore(data)
        _, token = store.create(protocol)  # P001 in both folders: the same seeds and order
        registry = SessionRegistry(
            store, protocol, clock_factory=AcceleratedClock, release_after_s=0.2
        )
        s = registry.get(token, keys=PilotKeys(make_pilot("noop", fp, seed=0)))
        unsubscribe = s.add_listener(lambda kind, payload: None)  # the page
        views = []
        try:
            s.accept_consent()
            s.finish_instructions()
            for _ in range(3):  # practice x 2 and the first copilot's first episode
                wait_view(s, lambda v: v.can_start)
                n = len(s.outcomes())
                s.press_start()
                wait_view(s, lambda v, n=n: len(s.outcomes()) > n and v.can_start)
            views.append(s.view())
            if release:
                unsubscribe()  # the page is gone and does not come back in time
                wait_view(s, lambda v: registry.live() == [], page=False)
                s = registry.get(token, keys=PilotKeys(make_pilot("noop", fp, seed=0)))
                s.add_listener(lambda kind, payload: None)  # the link opened again
                views.append(wait_view(s, lambda v: v.can_start))
            drive(s, np.random.default_rng(0), timeout_s=120)
        finally:
            registry.close_all()
        return data / "P001", views

    pdir, views = run(tmp_path / "released", release=True)
    ref, _ = run(tmp_path / "reference", release=False)
    before, after = views
    same = ("phase", "block_index", "episode", "plan_episode", "last_outcome", "copilot_label")
    assert [getattr(after, k) for k in same] == [getattr(before, k) for k in same]
    assert (after.block_index, after.episode) == (1, 2)
    events = read_events(pdir)
    released = [e for e in events if e["type"] == "released"]
    # (The second session was closed by close_all, as soon as it was done: no release.)
    assert [(e["reason"], e["phase"]) for e in released] == [("unattended", "break")]
    assert not any(e["type"] == "episode_aborted" for e in events)

    def played(p: Path) -> list:
        evs = read_events(p)
        ends = [
            (e["episode_key"], e["steps"], e["return"]) for e in evs if e["type"] == "episode_end"
        ]
        tunes = [(e["episode_key"], e["checkpoint_sha256"], e["learner_state_sha256"], e["loss"])
                 for e in evs if e["type"] == "finetune"]  # fmt: skip
        assert all(e["updates"] == e["requested_updates"] for e in evs if e["type"] == "finetune")
        return ends, tunes, json.loads((p / "survey.json").read_text())["answers"]

    assert played(pdir) == played(ref)
    # Wall times, and the key source's message counter (a new source counts from 1 again, as a
    # reloaded page does); everything else is the same flight.
    clock = ("client_ms", "server_t", "key_seq")
    for e in (e for e in read_events(ref) if e["type"] == "episode_end"):
        with np.load(pdir / e["transitions"]) as a, np.load(ref / e["transitions"]) as b:
            assert a.files == b.files
            same = [np.array_equal(a[k], b[k], equal_nan=True) for k in a.files if k not in clock]
            assert all(same), e["episode_key"]
