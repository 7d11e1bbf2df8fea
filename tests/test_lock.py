"""The pre-registration lock: `lock` freezes protocol, texts, copilots, code and the analysis
command; `serve --lock` refuses any difference (one line each) through the real CLI; sessions
served under the lock record its hash; `analyze --lock` names who ran without it.

Real files throughout: a copy of the smoke protocol with its own texts and fresh copilots in the
test's folder (so they can be changed), real bots through the real Session, the real analysis.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from helpers import REPO, cli, full_pilot, smoke_protocol

from study_server.copilot.agent import Copilot
from study_server.evaluation.report import AnalyzeConfig
from study_server.experimenter.bot import BotConfig, run_bot
from study_server.experimenter.dry_run import DryRunConfig, dry_run
from study_server.experimenter.lock import LockConfig, differences, read_lock
from study_server.provenance import code_version
from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_events


def study(tmp: Path) -> Path:
    """The smoke protocol with its texts copied beside it (in ``tmp/texts``) and fresh copilots:
    every locked file is the test's own."""
    texts = tmp / "texts"
    texts.mkdir(exist_ok=True)
    swap = {}
    for key in ("consent", "instructions", "debrief"):
        shutil.copy(REPO / "web_assets" / f"{key}.md", texts / f"{key}.md")
        swap[f'"{REPO}/web_assets/{key}.md"'] = f'"{texts / key}.md"'
    return smoke_protocol(tmp, **swap)


def make_lock(tmp: Path, protocol: Path) -> Path:
    out = tmp / "study.lock"
    # The checkout under test may have uncommitted changes: the lock then records them.
    LockConfig(protocol=protocol, out=out, allow_dirty=True, analysis="study-server analyze").run()
    return out


def test_lock_records_every_file_and_matches_itself(tmp_path):
    protocol = study(tmp_path)
    path = make_lock(tmp_path, protocol)
    lock = read_lock(path)
    loaded = load_protocol(protocol)
    assert lock.protocol_sha256 == loaded.sha256
    assert set(lock.data["texts"]) == {"consent", "instructions", "debrief"}
    assert set(lock.data["checkpoints"]) == {"emp", "noemp"}
    assert lock.code_version == code_version()
    assert lock.analysis == "study-server analyze"
    assert differences(lock, loaded) == []
    # A pre-registered lock is never replaced by accident.
    with pytest.raises(SystemExit, match="exists: pass --overwrite"):
        LockConfig(protocol=protocol, out=path, allow_dirty=True).run()
    assert read_lock(path).sha256 == lock.sha256


@pytest.mark.slow
def test_serve_refuses_a_changed_checkpoint_text_and_protocol(tmp_path):
    protocol = study(tmp_path)
    lock = make_lock(tmp_path, protocol)
    # Another copilot at the same path, an edited consent form, an edited protocol.
    Copilot(seed=999).save(tmp_path / "copilot_emp.pt")
    consent = tmp_path / "texts" / "consent.md"
    consent.write_text(consent.read_text() + "\nOne more sentence.\n")
    protocol.write_text(protocol.read_text().replace("pause_s = 0.1", "pause_s = 0.2"))
    data = tmp_path / "data"
    res = cli(
        "serve", "--port", "0", "--protocol", str(protocol), "--data", str(data),
        "--lock", str(lock), cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 1, (res.stdout, res.stderr)
    assert "Traceback" not in res.stderr and "Open http" not in res.stdout
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 3, res.stderr
    assert all(line.startswith(f"error: {lock}: ") for line in lines)
    protocol_line, consent_line, checkpoint_line = lines
    assert f"protocol: {protocol} has sha256" in protocol_line
    assert "texts.consent: texts/consent.md has sha256" in consent_line
    assert "conditions.emp.checkpoint: copilot_emp.pt has sha256" in checkpoint_line
    assert not data.exists() or not any(data.iterdir())


@pytest.mark.slow
def test_serve_refuses_another_code_version(tmp_path):
    protocol = study(tmp_path)
    lock = make_lock(tmp_path, protocol)
    data = json.loads(lock.read_text())
    data["code"]["version"] = data["code"]["commit"] = "0" * 40  # locked on another commit
    lock.write_text(json.dumps(data))
    res = cli(
        "serve", "--port", "0", "--protocol", str(protocol), "--lock", str(lock), cwd=tmp_path
    )
    assert res.returncode == 1, (res.stdout, res.stderr)
    assert res.stderr == (
        f"error: {lock}: code version: running {code_version()}, the lock has {'0' * 40}\n"
    )


@pytest.mark.slow
def test_a_malformed_lock_is_one_line(tmp_path):
    protocol = study(tmp_path)
    bad = tmp_path / "bad.lock"
    bad.write_text('{"format": "something else"}')
    res = cli("serve", "--port", "0", "--protocol", str(protocol), "--lock", str(bad), cwd=tmp_path)
    assert res.returncode == 1
    assert res.stderr.startswith(f"error: {bad}: not a lock file") and res.stderr.count("\n") == 1


@pytest.fixture(scope="module")
def locked_study(tmp_path_factory):
    """Two bots under the lock (a locked dry run), then one without it, in one data folder."""
    tmp = tmp_path_factory.mktemp("locked")
    protocol = study(tmp)
    lock = make_lock(tmp, protocol)
    data = tmp / "participants"
    pilot = str(full_pilot(tmp))
    report, summary = dry_run(
        DryRunConfig(
            protocol=protocol, bots=2, data=data, out=tmp / "dry", lock=lock, full_pilot=pilot
        )
    )
    unlocked = run_bot(BotConfig(pilot="laggy", protocol=str(protocol), data=str(data), seed=7))
    return data, read_lock(lock), report, summary, unlocked.participant_id


def session_opens(data: Path, pid: str) -> list[dict]:
    return [e for e in read_events(data / pid) if e["type"] == "session_open"]


def test_sessions_served_under_the_lock_record_its_hash(locked_study):
    data, lock, report, summary, unlocked = locked_study
    for pid in ("P001", "P002"):
        opens = session_opens(data, pid)
        assert opens and all(e["lock_sha256"] == lock.sha256 for e in opens)
    assert [e["lock_sha256"] for e in session_opens(data, unlocked)] == [None]
    text = report.read_text()
    assert "All 2 included participants ran every session under the lock." in text
    assert f"under the lock {lock.path}" in summary


def test_analyze_lists_a_participant_who_ran_without_the_lock(locked_study, tmp_path, capsys):
    data, lock, _, _, unlocked = locked_study
    AnalyzeConfig(out=tmp_path / "report", data=data, lock=lock.path, skip_rrd_check=True).run()
    printed = capsys.readouterr().out
    text = (tmp_path / "report" / "report.md").read_text()
    assert "## Pre-registration lock" in text
    assert f"- Lock `{lock.path}` sha256 `{lock.sha256}`" in text
    assert "- Pre-registered analysis: `study-server analyze`." in text
    assert "1 of 3 included participants did not run every session under the lock" in text
    assert f"| {unlocked} | none |" in text
    assert "| P001 |" not in text.split("## Pre-registration lock")[1].split("## ")[0]
    assert f"not under the lock {lock.path}: {unlocked} (sessions' locks: none)" in printed
    assert "DRY RUN" not in text  # only dry-run reports say so
