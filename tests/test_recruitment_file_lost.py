"""Issue 31: a deleted ``participants/recruitment.json`` is damage, not an empty study, once
participants came through the open link (each one's ``created`` event says so, without the ID):
the open link stops (the "unavailable" page for every arrival, one log line), ``verify`` names
it and ``export --recruitment-ids`` refuses instead of writing "0 recruiting IDs"."""

from __future__ import annotations

import json
import logging

import pytest
from helpers import REPO, SMOKE

from study_server.experimenter.commands import ExportConfig
from study_server.experimenter.verify import verify_store
from study_server.server import recruitment_ids
from study_server.server.open_link import OpenLink
from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore

PID_A = "5f3c1a2b9d8e7f6a5b4c3d2e"
PID_B = "0123456789abcdef01234567"
RECRUITMENT = """
[recruitment]
platform = "prolific"
completion_code = "C1A2B3C4"
"""


@pytest.fixture
def study(tmp_path):
    path = tmp_path / "protocols" / "x.toml"
    path.parent.mkdir()
    path.write_text(SMOKE.read_text(encoding="utf-8") + RECRUITMENT, encoding="utf-8")
    protocol = load_protocol(path, root=REPO, check_files=False)
    store = ParticipantStore(tmp_path / "participants")
    return path, protocol, store


def arrive(link: OpenLink, rid: str):
    return link.arrive({"study": "smoke", "PROLIFIC_PID": rid})


def test_each_open_link_participant_records_it_came_through_the_link_without_the_id(study):
    _, protocol, store = study
    link = OpenLink(store, protocol)
    assert arrive(link, PID_A).kind == "created"
    store.create(protocol)  # as participant new does
    created = [store.events(pid)[0] for pid in ("P001", "P002")]
    assert created[0]["created_by"] == {"command": "open link", "platform": "prolific",
                                        "study": "smoke"}  # fmt: skip
    assert "created_by" not in created[1]  # participant new's
    assert recruitment_ids.open_link_participants(store.root) == ["P001"]
    assert PID_A not in (store.dir("P001") / "events.jsonl").read_text()


def test_the_file_exists_before_the_first_open_link_participant(study):
    _, protocol, store = study
    store.root.mkdir()
    assert not recruitment_ids.path_of(store.root).exists()
    assert recruitment_ids.read_ids(store.root) == {}  # nobody came through the link yet
    assert arrive(OpenLink(store, protocol), PID_A).kind == "created"
    assert json.loads(recruitment_ids.path_of(store.root).read_text())["studies"]["smoke"]


def test_a_deleted_recruitment_file_stops_the_open_link_and_is_named(study, caplog, tmp_path):
    _, protocol, store = study
    link = OpenLink(store, protocol)
    assert arrive(link, PID_A).kind == "created"
    assert arrive(link, PID_B).kind == "created"
    recruitment_ids.path_of(store.root).unlink()

    # A returning ID would get a second participant at consent, a new one would be unpaid.
    with caplog.at_level(logging.INFO, logger="study_server.server.open_link"):
        kinds = [arrive(link, rid).kind for rid in (PID_A, PID_B, "f" * 24, PID_A)]
    assert kinds == ["unavailable"] * 4
    assert [r.id for r in store.list()] == ["P001", "P002"]
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and lines[0].startswith("open link stopped: "), lines
    assert "recruitment.json: missing, while P001, P002 came through the open link" in lines[0]
    assert PID_A not in lines[0]

    problems = [str(p) for p in verify_store(store.root)[0]]
    assert len(problems) == 1, problems
    assert problems[0].startswith("recruitment.json: missing, while P001, P002 came through"), (
        problems
    )

    out = tmp_path / "ids.csv"
    with pytest.raises(SystemExit) as e:
        ExportConfig(data=store.root, recruitment_ids=out).run()
    assert "recruitment.json: missing, while P001, P002" in str(e.value)
    assert not out.exists()  # not a file saying "0 recruiting IDs"

    # Restored from a backup: the link is open again, and the IDs find their participants.
    recruitment_ids._write(
        store.root,
        {"smoke": {PID_A: {"participant": "P001", "params": {}, "created": ""},
                   PID_B: {"participant": "P002", "params": {}, "created": ""}}},
    )  # fmt: skip
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="study_server.server.open_link"):
        back = arrive(link, PID_A)
    assert (back.kind, back.record.id) == ("resumed", "P001")
    assert any("is back" in r.getMessage() for r in caplog.records)
    assert verify_store(store.root)[0] == []


def test_without_open_link_participants_a_missing_file_is_no_damage(study, tmp_path):
    _, protocol, store = study
    store.create(protocol)  # as participant new does
    assert verify_store(store.root)[0] == []
    out = tmp_path / "ids.csv"
    ExportConfig(data=store.root, recruitment_ids=out).run()
    assert out.read_text().count("\n") == 1  # the header: nobody came through a link
