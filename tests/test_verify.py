"""`study-server verify`: every participant folder checked against its event log, one line per
problem, exit status 1 when there is any. Real folders (two participants played to the end by
the bot's driver, one only created, one withdrawn with their data deleted), each damaged once."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, copy_of, shipped_smoke

from study_server.experimenter.verify import verify_store
from study_server.server.recorder import read_events
from study_server.server.storage import ParticipantStore


def ends(pdir: Path) -> list[dict]:
    return [e for e in read_events(pdir) if e["type"] == "episode_end"]


def finetune(pdir: Path) -> dict:
    return next(e for e in read_events(pdir) if e["type"] == "finetune")


def edit_events(pdir: Path, fn, renumber: bool = False) -> None:
    """Rewrite events.jsonl line by line: ``fn(i, event)`` returns the new event or None (drop);
    ``renumber``: then give the events left a gap-free seq (a careful forger)."""
    lines = (pdir / "events.jsonl").read_text().splitlines()
    out = []
    for i, line in enumerate(lines):
        e = fn(i, json.loads(line))
        if e is not None:
            out.append(json.dumps({**e, "seq": len(out)} if renumber else e))
    (pdir / "events.jsonl").write_text("\n".join(out) + "\n")


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def drop_last_rows(path: Path) -> None:
    with np.load(path) as npz:
        arrays = {k: npz[k][:-1] for k in npz.files}
    np.savez(path, **arrays)


def set_field(pdir: Path, type: str, field: str, value) -> None:
    def fn(i, e):
        if e["type"] == type and not fn.done:
            e[field], fn.done = value, True
        return e

    fn.done = False
    edit_events(pdir, fn)


# name -> (damage to P001's folder, the line verify must print[, how many lines it may print:
# 1 unless the damage really breaks more than one thing])
DAMAGE = {
    "record truncated": (
        lambda p: truncate(p / "participant.json"),
        "P001/participant.json: unreadable (",
    ),
    "record deleted": (
        lambda p: (p / "participant.json").unlink(),
        "P001/participant.json: missing",
    ),
    "record of another folder": (
        lambda p: shutil.copy(p.parent / "P002" / "participant.json", p / "participant.json"),
        "P001/participant.json: says it is P002, in folder P001",
    ),
    "protocol edited": (
        lambda p: (p / "protocol.toml").write_text((p / "protocol.toml").read_text() + "\n"),
        "P001/protocol.toml: sha256 differs",
    ),
    "log deleted": (lambda p: (p / "events.jsonl").unlink(), "P001/events.jsonl: missing, but"),
    "log emptied": (
        lambda p: (p / "events.jsonl").write_bytes(b""),
        "P001/events.jsonl: empty, but",
    ),
    "log line lost": (
        lambda p: edit_events(p, lambda i, e: None if i == 4 else e),
        "P001/events.jsonl: seq jumps from 3 to 5 (1 event missing)",
    ),
    "log line garbled": (
        lambda p: (p / "events.jsonl").write_text(
            (p / "events.jsonl").read_text().replace('"type": "phase"', '"type": phase', 1)
        ),
        "P001/events.jsonl: malformed line 3",
        2,  # and the sequence misses that event
    ),
    "log torn": (
        lambda p: truncate(p / "events.jsonl", 0.99),
        "P001/events.jsonl: torn last line",
        2,  # the last event (the final fine-tune) is the one cut off
    ),
    "log with a seq repeated": (
        lambda p: edit_events(p, lambda i, e: {**e, "seq": 2} if i == 3 else e),
        "P001/events.jsonl: seq 2 after 2 (repeated or out of order)",
        2,  # then 4 follows 2
    ),
    "log of another participant": (
        lambda p: shutil.copy(p.parent / "P002" / "events.jsonl", p / "events.jsonl"),
        "P001/events.jsonl: does not start with the created event of P001",
        99,  # and no recording matches it
    ),
    "episode rrd deleted": (
        lambda p: (p / ends(p)[0]["rrd"]).unlink(),
        "P001/rrd/b0e01a1.rrd: missing (episode_end b0e01a1)",
    ),
    "episode rrd altered": (
        lambda p: (p / ends(p)[1]["rrd"]).open("ab").write(b"\0"),
        "P001/rrd/b0e02a1.rrd: sha256 differs from the one recorded in episode_end b0e02a1",
    ),
    "episode rrd outside the folder": (
        lambda p: set_field(p, "episode_end", "rrd", "../P002/rrd/b0e01a1.rrd"),
        "P001/events.jsonl: episode_end b0e01a1: ../P002/rrd/b0e01a1.rrd is not a path inside",
    ),
    "recording failed": (
        lambda p: set_field(p, "episode_end", "rrd_error", "OSError(28, 'No space left')"),
        "P001/events.jsonl: episode_end b0e01a1: its recording failed (OSError(28",
    ),
    "transitions deleted": (
        lambda p: (p / ends(p)[0]["transitions"]).unlink(),
        "P001/transitions/b0e01a1.npz: missing (episode_end b0e01a1)",
    ),
    "transitions truncated": (
        lambda p: truncate(p / ends(p)[0]["transitions"]),
        "P001/transitions/b0e01a1.npz: unreadable (",
    ),
    "transitions one row short": (
        lambda p: drop_last_rows(p / ends(p)[0]["transitions"]),
        "P001/transitions/b0e01a1.npz: ",
    ),
    "checkpoint altered": (
        lambda p: (p / finetune(p)["checkpoint"]).open("ab").write(b"\0"),
        "sha256 differs from the one recorded in finetune b1e01a1",
    ),
    "learner state deleted": (
        lambda p: (p / finetune(p)["learner_state"]).unlink(),
        ".learner.pt: missing (finetune b1e01a1)",
    ),
    "fine-tune never recorded": (
        lambda p: edit_events(p, lambda i, e: None if e["type"] == "finetune" else e, True),
        "P001/events.jsonl: episode_end b1e01a1 (",
        4,  # one per copilot episode
    ),
    "session.rrd truncated": (
        lambda p: truncate(p / "session.rrd"),
        "P001/session.rrd: unreadable (",
    ),
    "session.rrd deleted": (lambda p: (p / "session.rrd").unlink(), "P001/session.rrd: missing ("),
    "session.rrd short of episodes": (
        lambda p: shutil.copy(p / "rrd" / "b0e01a1.rrd", p / "session.rrd"),
        "P001/session.rrd: lacks episodes b0e02a1, b1e01a1, b1e02a1, b2e01a1, b2e02a1",
    ),
    "survey garbled": (lambda p: truncate(p / "survey.json"), "P001/survey.json: unreadable ("),
    "survey deleted": (
        lambda p: (p / "survey.json").unlink(),
        "P001/survey.json: missing (events.jsonl records a survey)",
    ),
    "withdrawal marker garbled": (
        lambda p: (p / "withdrawn.json").write_text("{"),
        "P001/withdrawn.json: unreadable (",
    ),
    "assignments garbled": (
        lambda p: (p.parent / "assignments.json").write_text("{"),
        "assignments.json: unreadable (",
    ),
}


@pytest.fixture
def folder(study, tmp_path):
    """A copy of the study plus P004, withdrawn with their data deleted, and an empty P005
    (a creation killed after its mkdir): neither is a problem."""
    store = copy_of(study, tmp_path)
    record, _ = store.create(shipped_smoke())
    store.withdraw(record.id, reason="test", delete_data=True, wait_s=5)
    (store.root / "P005").mkdir()
    return store


def test_an_intact_study_has_no_problem(folder):
    problems, n = verify_store(folder.root)
    assert problems == [] and n == 5


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_each_damage_is_one_line(folder: ParticipantStore, damage):
    fn, line, *most = DAMAGE[damage]
    fn(folder.dir("P001"))
    problems = [str(p) for p in verify_store(folder.root)[0]]
    assert any(line in p for p in problems), problems
    assert all(p.startswith(("P001/", "assignments.json")) for p in problems), problems
    assert len(problems) <= (most[0] if most else 1), problems


@pytest.mark.slow
def test_the_command_line_exits_1_on_a_problem_and_0_when_none(folder):
    def verify():
        return subprocess.run(
            [sys.executable, "-m", "study_server.cli", "verify", "--data", str(folder.root)],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=120,
        )

    run = verify()
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout == f"verify: 5 participant folders in {folder.root}, 0 problems\n"
    (folder.dir("P002") / "rrd" / "b1e02a1.rrd").unlink()
    truncate(folder.dir("P001") / "participant.json")
    run = verify()
    assert run.returncode == 1 and run.stderr == ""
    lines = run.stdout.splitlines()
    assert lines[0].startswith("P001/participant.json: unreadable (")
    assert lines[1] == "P002/rrd/b1e02a1.rrd: missing (episode_end b1e02a1)"
    assert lines[2] == f"verify: 5 participant folders in {folder.root}, 2 problems"
