"""Bots: Laggy and Noisy scripted participants complete the smoke protocol through the Session
API, leave complete and consistent files, and several bots in a row get balanced orders."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import REPO, full_pilot, smoke_protocol, wait_event

from study_server.experimenter.bot import BotConfig
from study_server.experimenter.commands import export_rows
from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_events, read_rrd_steps
from study_server.server.storage import ParticipantStore

PILOTS = ("laggy", "noisy", "noop", "sensor")


@pytest.fixture(scope="module")
def bots(tmp_path_factory):
    """Four bots in a row in one data folder: (data dir, protocol, [BotResult], printed)."""
    tmp = tmp_path_factory.mktemp("bots")
    protocol = smoke_protocol(tmp)
    data = tmp / "participants"
    results, printed = [], []
    for i, pilot in enumerate(PILOTS):
        cfg = BotConfig(
            pilot=pilot, protocol=str(protocol), data=str(data), seed=i,
            full_pilot=str(full_pilot(tmp)),
        )  # fmt: skip
        results.append(cfg.run())
        printed.append(results[-1].summary())
    return data, load_protocol(protocol), results, printed


def sha256(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("index", [0, 1], ids=["laggy", "noisy"])
def test_bot_completes_the_protocol_with_consistent_files(bots, index):
    data, protocol, results, _ = bots
    r = results[index]
    n = protocol.practice.episodes + 2 * protocol.condition_block.episodes
    pdir = data / r.participant_id
    store = ParticipantStore(data)
    assert store.status(r.participant_id) == "done"
    assert len(r.outcomes) == n

    events = read_events(pdir)
    ends = [e for e in events if e["type"] == "episode_end"]
    assert len(ends) == n and all(e["attempt"] == 1 for e in ends)
    assert [e["block"] for e in ends] == [0, 0, 1, 1, 2, 2]
    assert [e["condition"] for e in ends[2:]] == [r.order[0]] * 2 + [r.order[1]] * 2
    assert [e["label"] for e in ends] == [None, None, "A", "A", "B", "B"]

    # The recording read back has the same episodes with the same step counts.
    df = read_rrd_steps(pdir / "session.rrd")
    per_episode = df.groupby("episode_key", sort=False).size()
    assert list(per_episode.index) == [e["episode_key"] for e in ends]
    assert list(per_episode) == [e["steps"] for e in ends]
    # ... as have the export rows and the transitions.
    rows = [row for row in export_rows(data) if row["participant"] == r.participant_id]
    assert [row["episode_key"] for row in rows] == [e["episode_key"] for e in ends]
    for e in ends:
        with np.load(pdir / e["transitions"]) as z:
            assert len(z["executed_action"]) == e["steps"]
            assert np.allclose(z["reward"].sum(), e["return"], atol=1e-3)
        assert sha256(pdir / e["rrd"]) == e["rrd_sha256"]

    # Every fine-tune left its checkpoint, and each episode ran with the latest one.
    fts = [e for e in events if e["type"] == "finetune"]
    assert len(fts) == 2 * protocol.condition_block.episodes
    for ft in fts:
        assert sha256(pdir / ft["checkpoint"]) == ft["checkpoint_sha256"]
    for cond in r.order:
        mine = [e for e in ends if e["condition"] == cond]
        tuned = [ft for ft in fts if ft["condition"] == cond]
        assert mine[0]["copilot_sha256"] == sha256(protocol.conditions[cond].checkpoint)
        assert [e["copilot_sha256"] for e in mine[1:]] == [
            ft["checkpoint_sha256"] for ft in tuned[:-1]
        ]
    survey = json.loads((pdir / "survey.json").read_text())
    assert set(survey["answers"]) == {it.id for it in protocol.survey_items(r.labels)}


def test_bots_in_a_row_get_balanced_orders(bots):
    _, protocol, results, _ = bots
    orders = [r.order for r in results]
    assert set(orders) == set(protocol.orders())
    assert orders[0] != orders[1] and orders[2] != orders[3]  # balanced on completions


def test_bot_summary_names_the_outcomes_per_block(bots):
    _, _, results, printed = bots
    text = printed[0]
    assert results[0].participant_id in text
    for line in ("practice (solo)", "block 1: copilot A", "block 2: copilot B"):
        assert line in text


def test_the_analysis_names_the_code_that_ran_the_sessions(bots):
    """Each session records the server's code version when it opens (``session_open``), and
    the report's inputs name those versions, not only the one that created the participant."""
    from study_server.evaluation.load import load_dataset
    from study_server.provenance import code_version

    data, _, results, _ = bots
    ds = load_dataset(data, read_steps=False)
    assert {p.pid for p in ds.included} >= {r.participant_id for r in results}
    for p in ds.included:
        assert p.session_code_versions == (code_version(),)


@pytest.mark.slow
def test_a_killed_bot_is_picked_up_by_the_next_run(tmp_path):
    """SIGKILL mid-episode leaves the bot's participant playing; the same command run again goes
    on with that participant (the cut-off episode replayed) to the end instead of creating a new
    one. A bot with another seed is another scripted person: it does not take it; --no-resume
    always starts afresh."""
    protocol = smoke_protocol(tmp_path)
    fp = full_pilot(tmp_path)
    data = tmp_path / "participants"
    cmd = [
        sys.executable, "-m", "study_server.experimenter.bot", "--pilot", "laggy", "--protocol",
        str(protocol), "--data", str(data), "--full-pilot", str(fp),
    ]  # fmt: skip
    proc = subprocess.Popen(
        [*cmd, "--realtime"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    pdir = data / "P001"
    try:
        wait_event(pdir, lambda e: e.get("episode_key") == "b1e01a1", proc)
        time.sleep(0.4)  # mid-episode: 60 steps take 1.2 s at 50 Hz
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    store = ParticipantStore(data)
    assert store.status("P001") == "playing"

    other = BotConfig(pilot="laggy", protocol=str(protocol), data=str(data), full_pilot=str(fp),
                      seed=1).run()  # fmt: skip
    assert (other.participant_id, other.resumed) == ("P002", False)

    again = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "participant P001 (resumed)" in again.stdout
    assert store.status("P001") == "done"
    events = read_events(pdir)
    assert [(e["episode_key"], e["reason"]) for e in events if e["type"] == "episode_aborted"] == [
        ("b1e01a1", "server_restart")
    ]
    ends = [e["episode_key"] for e in events if e["type"] == "episode_end"]
    assert ends == ["b0e01a1", "b0e02a1", "b1e01a2", "b1e02a1", "b2e01a1", "b2e02a1"]
    assert sorted(p.name for p in data.glob("P*")) == ["P001", "P002"]

    fresh = BotConfig(pilot="laggy", protocol=str(protocol), data=str(data), full_pilot=str(fp),
                      resume=False).run()  # fmt: skip
    assert (fresh.participant_id, fresh.resumed) == ("P003", False)
    created = read_events(data / "P003")[0]
    assert created["created_by"] == {"command": "bot", "pilot": "laggy", "seed": 0}
