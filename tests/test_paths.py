"""Paths built from names (condition names, episode keys, paths recorded in events.jsonl) stay
inside the participant's folder: ``participant_folder.inside`` on real files, and the recorder
refusing to write an episode whose key leads out."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import SMOKE

from study_server.server.condition_copilot import ConditionCopilot
from study_server.server.participant_folder import OutsideFolder, inside
from study_server.server.protocol import load_protocol
from study_server.server.recorder import Recorder, StepRecord
from study_server.server.storage import ParticipantStore


def test_inside_keeps_names_in_the_folder(tmp_path):
    pdir = tmp_path / "P001"
    (pdir / "checkpoints").mkdir(parents=True)
    assert inside(pdir, "checkpoints/emp_b1e01a1.pt") == pdir / "checkpoints" / "emp_b1e01a1.pt"
    assert inside(pdir, Path("transitions") / "b0e01a1.npz") == pdir / "transitions/b0e01a1.npz"
    assert inside(pdir, "checkpoints/../events.jsonl") == pdir / "checkpoints/../events.jsonl"
    for rel in ("../P002/events.jsonl", "checkpoints/../../x", "/etc/passwd", "../../../../tmp/x"):
        with pytest.raises(OutsideFolder, match="not inside the participant folder"):
            inside(pdir, rel)
    # A symlink inside the folder that points out of it is outside, too.
    (tmp_path / "elsewhere").mkdir()
    (pdir / "link").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(OutsideFolder):
        inside(pdir, "link/x.pt")
    # A participant folder reached through a symlink is still itself.
    (tmp_path / "alias").symlink_to(pdir)
    assert inside(tmp_path / "alias", "checkpoints/x.pt") == tmp_path / "alias/checkpoints/x.pt"


def test_recorder_writes_nothing_outside_the_participant_folder(tmp_path):
    protocol = load_protocol(SMOKE, check_files=False)
    store = ParticipantStore(tmp_path / "data")
    record, _ = store.create(protocol)
    pdir = store.dir(record.id)
    before = {p for p in tmp_path.rglob("*") if not p.is_relative_to(pdir)}
    r = Recorder(pdir, record, protocol)
    key = "../../../escape"  # rrd/<key>.rrd and transitions/<key>.npz would land in tmp_path
    try:
        r.log_step(key, StepRecord(0, 0, 0.0, np.zeros(9), 1, 4, None, 4, -1.0, None, None, 1.0))
        with pytest.raises(OutsideFolder):
            r.end_episode(key, {"steps": 1}, {"obs": np.zeros((1, 9))})
    finally:
        r.close()
    after = {p for p in tmp_path.rglob("*") if not p.is_relative_to(pdir)}
    assert after == before, sorted(map(str, after - before))


def test_a_resumed_log_cannot_point_a_copilot_outside_the_folder(tmp_path):
    protocol = load_protocol(SMOKE, check_files=False)
    pdir = tmp_path / "P001"
    pdir.mkdir()
    cc = ConditionCopilot(
        protocol.conditions["emp"], protocol.control("emp"), pdir, 0, lambda key: {}
    )
    fine = {"type": "finetune", "condition": "emp", "episode_key": "b1e01a1",
            "checkpoint": "checkpoints/emp_b1e01a1.pt",
            "checkpoint_sha256": "ab" * 32}  # fmt: skip
    cc.restore([fine])
    assert cc.checkpoint == pdir / "checkpoints" / "emp_b1e01a1.pt"
    for bad in ({"checkpoint": "../../outside.pt"}, {"learner_state": "/tmp/x.learner.pt"}):
        with pytest.raises(OutsideFolder):
            cc.restore([{**fine, **bad}])


def test_a_pinned_checkpoint_sha256_is_what_the_copilot_must_load():
    protocol = load_protocol(SMOKE.with_name("ave_lunar_lander.toml"))
    cond = protocol.conditions["emp"]
    cc = ConditionCopilot(cond, protocol.control("emp"), Path("."), 0, lambda key: {})
    assert cc.expected_sha256 == cond.checkpoint_sha256 is not None
