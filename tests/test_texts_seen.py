"""Each participant's record keeps the sha256 of the consent, instructions and debrief texts as
the protocol held them at their creation (issue 28), so a text edited mid-study (with or without
a lock) shows: in `participant list` (a column and a note naming who read which version) and in
the report's inputs."""

from __future__ import annotations

import hashlib
import json

from helpers import REPO, SMOKE

from study_server.evaluation.report import texts_md
from study_server.experimenter.commands import format_participants
from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantRecord, ParticipantStore


def test_a_consent_edited_mid_study_shows_in_the_list_and_the_report(tmp_path):
    consent = tmp_path / "consent.md"
    consent.write_text("Version one of the consent.\n", encoding="utf-8")
    path = tmp_path / "protocols" / "s.toml"
    path.parent.mkdir()
    text = SMOKE.read_text(encoding="utf-8").replace('"web_assets/consent.md"', f'"{consent}"')
    path.write_text(text, encoding="utf-8")
    store = ParticipantStore(tmp_path / "participants")
    first, _ = store.create(load_protocol(path, root=REPO, check_files=False, allow_outside=True))
    v1 = hashlib.sha256(b"Version one of the consent.\n").hexdigest()
    assert first.texts_sha256["consent"] == v1 and set(first.texts_sha256) == {
        "consent", "instructions", "debrief"
    }  # fmt: skip
    on_disk = json.loads((store.dir("P001") / "participant.json").read_text())
    assert ParticipantRecord.from_json(on_disk).texts_sha256 == first.texts_sha256
    table = format_participants(store.root)
    assert f"consent:{v1[:8]}" in table and "note:" not in table  # one version: no note
    consent.write_text("Version two, edited mid-study.\n", encoding="utf-8")
    second, _ = store.create(load_protocol(path, root=REPO, check_files=False, allow_outside=True))
    v2 = second.texts_sha256["consent"]
    assert v2 != v1 and second.texts_sha256["debrief"] == first.texts_sha256["debrief"]
    table = format_participants(store.root)
    assert (
        f"note: protocol smoke: the consent text differs between participants: "
        f"{v1[:8]} (P001); {v2[:8]} (P002)"
    ) in table
    lines = texts_md(store.list())
    assert len(lines) == 3 and lines[-1].startswith("- **Note**: protocol smoke: the consent")


def test_a_record_from_before_the_hashes_reads_and_lists_as_unknown(tmp_path):
    store = ParticipantStore(tmp_path / "participants")
    store.create(load_protocol(SMOKE, check_files=False))
    path = store.dir("P001") / "participant.json"
    record = json.loads(path.read_text())
    del record["texts_sha256"]
    path.write_text(json.dumps(record))
    assert store.load("P001").texts_sha256 == {}
    assert format_participants(store.root).splitlines()[2].endswith("| smoke | - |")
