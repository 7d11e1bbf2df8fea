"""One bad participant folder never takes the study down: a damaged or deleted participant.json
is reported (one line: folder, file, problem) and left out while everyone else is listed,
exported, assigned and served; a lost event log never lets a restart overwrite recordings.

Real folders: participants made by ``ParticipantStore`` and played to the end by the bot's
driver through a real ``SessionRegistry`` / ``Session`` (accelerated clock, protocols/smoke.toml),
then damaged the way a careless hand or a bad copy would.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from helpers import SMOKE, copy_of, full_pilot, running_app, shipped_smoke, wait_for

from study_server.copilot.full_pilot import make_pilot
from study_server.experimenter.commands import (
    ExportConfig,
    ParticipantList,
    ParticipantNew,
    export_rows,
    format_participants,
)
from study_server.server.game_loop import AcceleratedClock, PilotKeys
from study_server.server.participant_folder import EventLogMissing, ParticipantWithdrawn
from study_server.server.recorder import read_events
from study_server.server.registry import SessionRegistry
from study_server.server.session import Phase
from study_server.server.storage import choose_order

# Ways participant.json gets damaged: cut short, overwritten, valid JSON of the wrong shape.
BAD_RECORDS = {
    "truncated": lambda b: b[: len(b) // 2],
    "garbage": lambda b: b"\x00\xff garbage {",
    "empty": lambda b: b"",
    "a list": lambda b: b"[1, 2, 3]",
    "no token": lambda b: b.replace(b'"token_sha256"', b'"token"'),
    "token not hex": lambda b: b.replace(b'"token_sha256": "', b'"token_sha256": "\xc3\xa9'),
    "order a string": lambda b: b.replace(b'"order": [', b'"order": "emp", "x": ['),
}


def hashes(pdir: Path) -> dict[str, str]:
    return {
        str(p.relative_to(pdir)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(pdir.rglob("*"))
        if p.is_file() and p.name != ".session.lock"
    }


@pytest.mark.parametrize("damage", list(BAD_RECORDS))
def test_a_damaged_record_is_reported_and_left_out_everywhere_else(study, tmp_path, capsys, damage):
    store = copy_of(study, tmp_path)
    path = store.dir("P001") / "participant.json"
    order_p001 = store.load("P001").order
    path.write_bytes(BAD_RECORDS[damage](path.read_bytes()))

    ParticipantList(data=store.root).run()
    out, err = capsys.readouterr()
    assert [line.split(" |")[0] for line in out.splitlines()[2:]] == ["| P002", "| P003"]
    assert format_participants(store.root) == out.strip()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: P001/participant.json: "), err
    assert "Traceback" not in err

    ExportConfig(out=tmp_path / "episodes.csv", data=store.root).run()
    out, err = capsys.readouterr()
    assert "warning: P001/participant.json: " in err
    assert {r["participant"] for r in export_rows(store.root)} == {"P002"}
    assert "6 episodes" in out

    # participant new: balanced over the participants that can be read (P001 is unknown).
    protocol = shipped_smoke()
    others = [(store.load(p).order, store.status(p)) for p in ("P002", "P003")]
    ParticipantNew(data=store.root, protocol=SMOKE, base_url="http://lab").run()
    out, err = capsys.readouterr()
    assert out.startswith("P004 http://lab/?p=") and "warning: P001/participant.json" in err
    assert store.load("P004").order == choose_order(protocol, 4, others)
    # assignments.json keeps P001's order: the one copy of it still readable.
    assignments = (store.root / "assignments.json").read_text()
    assert '"P001"' in assignments and list(order_p001)[0] in assignments


def test_a_deleted_record_is_reported_but_an_interrupted_creation_is_not(study, tmp_path, capsys):
    store = copy_of(study, tmp_path)
    (store.dir("P002") / "participant.json").unlink()
    (store.root / "P004").mkdir()  # `participant new` killed between mkdir and the first write
    ParticipantList(data=store.root).run()
    out, err = capsys.readouterr()
    assert "| P002 " not in out and "| P001 " in out
    assert err.strip().splitlines() == [
        "warning: P002/participant.json: missing (the folder holds checkpoints, events.jsonl, "
        "protocol.toml, rrd, session.rrd, survey.json, transitions); left out"
    ]
    ExportConfig(out=tmp_path / "episodes.csv", data=store.root).run()
    assert "warning: P002/participant.json: missing" in capsys.readouterr().err


def test_the_registry_serves_everyone_else_when_a_record_is_garbage(study, tmp_path):
    store = copy_of(study, tmp_path)
    _, tokens = study
    (store.dir("P001") / "participant.json").write_bytes(b"{ not json")
    registry = SessionRegistry(store, shipped_smoke(), clock_factory=AcceleratedClock)
    try:
        assert registry.get(tokens["P001"]) is None  # unknown: the record holding it is gone
        assert registry.get(tokens["P002"]).view().phase == Phase.DONE
        assert registry.get(tokens["P003"]).view().phase == Phase.CONSENT
    finally:
        registry.close_all()


@pytest.mark.parametrize("how", ["deleted", "emptied"])
def test_a_lost_event_log_refuses_the_participant_and_overwrites_nothing(
    study, tmp_path, capsys, how
):
    store = copy_of(study, tmp_path)
    _, tokens = study
    pdir = store.dir("P001")
    log = pdir / "events.jsonl"
    saved = log.read_bytes()
    if how == "deleted":
        log.unlink()
    else:
        log.write_bytes(b"")
    before = hashes(pdir)
    registry = SessionRegistry(store, shipped_smoke(), clock_factory=AcceleratedClock)
    try:
        with pytest.raises(EventLogMissing) as e:
            registry.get(
                tokens["P001"], keys=PilotKeys(make_pilot("noop", full_pilot(tmp_path), seed=0))
            )
        msg = str(e.value)
        assert msg.startswith(f"P001/events.jsonl: {'missing' if how == 'deleted' else 'empty'}")
        for needle in ("rrd", "transitions", "checkpoints", "survey.json", "restored", "withdraw"):
            assert needle in msg
        assert registry.live() == [] and hashes(pdir) == before  # nothing written, nothing lost
        assert registry.get(tokens["P002"]).view().phase == Phase.DONE  # the others: as usual
    finally:
        registry.close_all()
    assert hashes(pdir) == before

    ParticipantList(data=store.root).run()
    out, err = capsys.readouterr()
    assert "| P001 " in out and "| refused |" in out.splitlines()[2]
    assert err.strip() == f"warning: {msg}"

    # A participant whose log went missing before anything was recorded starts as usual.
    (store.dir("P003") / "events.jsonl").unlink()
    registry = SessionRegistry(store, shipped_smoke(), clock_factory=AcceleratedClock)
    try:
        assert registry.get(tokens["P003"]).view().phase == Phase.CONSENT
    finally:
        registry.close_all()

    # The experimenter decides: the restored log serves the participant again ...
    log.write_bytes(saved)
    registry = SessionRegistry(store, shipped_smoke(), clock_factory=AcceleratedClock)
    try:
        assert registry.get(tokens["P001"]).view().phase == Phase.DONE
    finally:
        registry.close_all()
    assert read_events(pdir)[: saved.count(b"\n")] == read_events_of(saved)
    # ... or withdrawing them (here with their data deleted) ends it for good.
    log.unlink()
    store.withdraw("P001", reason="log lost", delete_data=True, wait_s=5)
    registry = SessionRegistry(store, shipped_smoke(), clock_factory=AcceleratedClock)
    with pytest.raises(ParticipantWithdrawn):
        registry.get(tokens["P001"])
    assert store.problems() == []


def read_events_of(data: bytes) -> list[dict]:
    import json

    return [json.loads(line) for line in data.splitlines()]


@pytest.mark.browser
def test_every_link_works_while_one_folder_is_broken(study, tmp_path, page):
    """The real server and a real browser: a garbage participant.json made every link hang on
    "Connecting..."; now the others get their page, and the participant whose log is lost (or
    whose folder cannot be resumed) is told so."""
    store = copy_of(study, tmp_path)
    _, tokens = study
    protocol = shipped_smoke()
    record, token4 = store.create(protocol)
    (store.dir("P001") / "participant.json").write_bytes(b"\x00garbage")
    (store.dir("P002") / "events.jsonl").unlink()
    before = hashes(store.dir("P002"))
    # An edited log the session cannot resume from (a phase that does not exist).
    with open(store.dir(record.id) / "events.jsonl", "a") as f:
        f.write('{"seq": 1, "type": "phase", "phase": "flying"}\n')
    with running_app(protocol, store.root) as app:
        page.goto(app.url(tokens["P003"]))
        page.get_by_role("button", name="I agree").wait_for(timeout=60_000)
        assert app.client_for("P003") is not None

        page.goto(app.url(tokens["P002"]))
        page.get_by_text("Your session cannot be continued right now.").wait_for(timeout=60_000)
        assert app.client_for("P002") is None

        page.goto(app.url(token4))
        page.get_by_text("cannot be opened right now").wait_for(timeout=60_000)

        page.goto(app.url(tokens["P003"]))  # and the server still serves
        page.get_by_role("button", name="I agree").wait_for(timeout=60_000)
        wait_for(lambda: app.client_for("P003"), 30, "P003's page")
    assert hashes(store.dir("P002")) == before
