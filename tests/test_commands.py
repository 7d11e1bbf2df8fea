"""`participant new`, `participant list` and `export`, on real files and through the real CLI."""

from __future__ import annotations

import csv
import re
import shutil

import numpy as np
import pytest
from helpers import REPO, SMOKE
from helpers import cli as run_cli

from study_server.experimenter.commands import (
    EXPORT_COLUMNS,
    ExportConfig,
    ParticipantList,
    ParticipantNew,
    format_participants,
)
from study_server.server.protocol import load_protocol
from study_server.server.recorder import Recorder, StepRecord
from study_server.server.storage import ParticipantStore

LINK = re.compile(r"^(P\d{3}) (http://lab:8080/\?p=([A-Za-z0-9_-]{20,}))$")


def new(tmp_path, capsys) -> tuple[str, str]:
    ParticipantNew(
        data=tmp_path,
        protocol=SMOKE,
        base_url="http://lab:8080/",
        allow_missing_checkpoints=True,
    ).run()
    out = capsys.readouterr().out.strip()
    m = LINK.match(out)
    assert m, out
    return m.group(1), m.group(3)


def play(store, pid, protocol, episodes):
    """Finish episodes through the Recorder, as the session does: [(block, cond, label, ep)]."""
    r = Recorder(store.dir(pid), store.load(pid), protocol)
    for block, cond, label, ep in episodes:
        key = f"b{block}e{ep:02d}a0"
        r.log_step(key, StepRecord(0, 0, 0.0, np.zeros(9), 1, 4, None, 4, -100.0, None, None, 1.0))
        summary = {
            "block": block,
            "condition": cond,
            "label": label,
            "episode": ep,
            "attempt": 0,
            "seed": 10 + ep,
            "copilot_sha256": None if cond is None else "ab" * 32,
            "outcome": "crash",
            "steps": 1,
            "return": -100.0,
        }
        r.end_episode(key, summary, {})
    r.event("phase", phase="break", prev="playing", by="test")
    r.close()


def test_new_prints_id_and_link_and_the_token_finds_the_participant(tmp_path, capsys):
    pid, token = new(tmp_path, capsys)
    store = ParticipantStore(tmp_path)
    assert pid == "P001" and store.by_token(token).id == "P001"
    assert store.by_token(token + "x") is None
    for f in tmp_path.rglob("*"):
        if f.is_file():
            assert token not in f.read_text(errors="replace")
    assert new(tmp_path, capsys)[0] == "P002"


def test_list_shows_order_status_and_episodes(tmp_path, capsys):
    pid, _ = new(tmp_path, capsys)
    store = ParticipantStore(tmp_path)
    protocol = load_protocol(SMOKE, check_files=False)
    play(store, pid, protocol, [(0, None, None, 1), (0, None, None, 2)])
    ParticipantList(data=tmp_path).run()
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("| P001"))
    order = store.load(pid).order
    assert f"{order[0]} (A) -> {order[1]} (B)" in row
    assert "| break |" in row and "| 2/6 |" in row and "| smoke |" in row
    assert format_participants(tmp_path) == out.strip()


def test_export_has_one_row_per_episode_end_in_a_fixed_order(tmp_path, capsys):
    protocol = load_protocol(SMOKE, check_files=False)
    store = ParticipantStore(tmp_path)
    p1, _ = new(tmp_path, capsys)
    p2, _ = new(tmp_path, capsys)
    play(store, p2, protocol, [(0, None, None, 1)])
    play(store, p1, protocol, [(0, None, None, 1), (1, "emp", "A", 1), (1, "emp", "A", 2)])
    out = tmp_path / "out" / "episodes.csv"
    ExportConfig(out=out, data=tmp_path).run()
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    n_end = sum(1 for pid in (p1, p2) for e in store.events(pid) if e["type"] == "episode_end")
    assert len(rows) == n_end == 4
    assert list(rows[0]) == list(EXPORT_COLUMNS)
    assert [(r["participant"], r["block"], r["episode"]) for r in rows] == [
        ("P001", "0", "1"),
        ("P001", "1", "1"),
        ("P001", "1", "2"),
        ("P002", "0", "1"),
    ]
    assert rows[1]["condition"] == "emp" and rows[1]["copilot_label"] == "A"
    assert rows[0]["condition"] == "" and rows[1]["copilot_sha256"] == "ab" * 32
    assert rows[0]["outcome"] == "crash" and float(rows[0]["return"]) == -100.0
    first = out.read_bytes()
    ExportConfig(out=out, data=tmp_path).run()
    assert out.read_bytes() == first


@pytest.mark.slow
def test_cli_entry_points(tmp_path):
    def cli(*args):
        return run_cli(*args, cwd=REPO)

    res = cli("participant", "new", "--data", str(tmp_path), "--protocol", str(SMOKE),
              "--allow-missing-checkpoints")  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert re.fullmatch(r"P001 http://127\.0\.0\.1:8080/\?p=[A-Za-z0-9_-]+\n", res.stdout)


def test_new_refuses_an_invalid_protocol_and_creates_nothing(tmp_path):
    bad = tmp_path / "repo" / "protocols" / "bad.toml"
    bad.parent.mkdir(parents=True)
    shutil.copytree(REPO / "web_assets", tmp_path / "repo" / "web_assets")
    bad.write_text(SMOKE.read_text().replace("alpha = 0.8 ", "alpha = 1.5 ", 1))
    data = tmp_path / "data"
    with pytest.raises(SystemExit) as e:
        ParticipantNew(data=data, protocol=bad, allow_missing_checkpoints=True).run()
    assert "bad.toml: conditions.emp.alpha: must be in [0, 1], got 1.5" in str(e.value)
    with pytest.raises(SystemExit) as e:
        ParticipantNew(data=data, protocol=bad.with_name("nope.toml")).run()
    assert "nope.toml: cannot read" in str(e.value)
    assert ParticipantStore(data).list() == []


def test_new_refuses_texts_outside_the_project_unless_allowed(tmp_path, capsys):
    bad = tmp_path / "repo" / "protocols" / "bad.toml"
    bad.parent.mkdir(parents=True)
    shutil.copytree(REPO / "web_assets", tmp_path / "repo" / "web_assets")
    outside = tmp_path / "elsewhere.md"
    outside.write_text("# Consent kept elsewhere")
    bad.write_text(SMOKE.read_text().replace('"web_assets/consent.md"', f'"{outside}"'))
    data = tmp_path / "data"
    with pytest.raises(SystemExit) as e:
        ParticipantNew(data=data, protocol=bad, allow_missing_checkpoints=True).run()
    assert f"error: {bad}: texts.consent: {outside} is outside " in str(e.value)
    assert ParticipantStore(data).list() == []
    ParticipantNew(
        data=data, protocol=bad, allow_missing_checkpoints=True, allow_outside_paths=True
    ).run()
    assert capsys.readouterr().out.startswith("P001 ")
    assert "| 0/6 |" in format_participants(data)  # its copy's block sizes are still read
