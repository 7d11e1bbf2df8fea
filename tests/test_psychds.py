"""`export --format psych-ds` (issue 28): the episodes as a Psych-DS dataset beside today's CSV,
checked against the rules of the Psych-DS validator's schema (psych-ds/psychds-validator
src/setup/defaultSchema.json; the JavaScript validator is not in the npm registry:
`npm view psychds-validator` answered 404 on 2026-12-25). The check is shown to catch each kind
of error it names, so a dataset passing it is not passing a check that cannot fail."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from helpers import REPO

from study_server.experimenter.commands import EXPORT_COLUMNS, ExportConfig, export_csv
from study_server.server import psychds
from study_server.server.protocol import load_protocol
from study_server.server.storage import EventLog, ParticipantStore


def study(tmp_path: Path) -> Path:
    """Two participants with a few finished episodes in their event logs."""
    protocol = load_protocol(REPO / "protocols" / "smoke.toml", check_files=False)
    store = ParticipantStore(tmp_path / "participants")
    for _ in range(2):
        record, _ = store.create(protocol)
        log = EventLog(store.dir(record.id) / "events.jsonl")
        for ep in (1, 2):
            log.append(
                "episode_end", block=0, condition=None, label=None, episode=ep, attempt=1,
                outcome="crash", steps=40 + ep, episode_key=f"b0e{ep:02d}a1", seed=7,
                **{"return": -100.5}, fps=59.9, rtt_median_ms=12.0,
            )  # fmt: skip
        log.close()
    return store.root


def test_every_exported_column_is_described():
    assert list(psychds.COLUMNS) == list(EXPORT_COLUMNS)


def test_the_export_is_a_psych_ds_dataset_with_the_csvs_rows(tmp_path, capsys):
    data = study(tmp_path)
    out = tmp_path / "dataset"
    ExportConfig(out=out, data=data, format="psych-ds").run()
    assert "Psych-DS dataset, 4 episodes" in capsys.readouterr().out
    assert psychds.check_dataset(out) == []
    meta = json.loads((out / "dataset_description.json").read_text())
    assert meta["@type"] == "Dataset" and meta["@context"] == "http://schema.org/"
    assert [v["name"] for v in meta["variableMeasured"]] == list(EXPORT_COLUMNS)
    rows = list(csv.DictReader(io.StringIO((out / "data" / "study-smoke_data.csv").read_text())))
    assert rows == list(csv.DictReader(io.StringIO(export_csv(data))))  # the same rows


def test_the_check_catches_each_kind_of_error(tmp_path):
    data = study(tmp_path)
    out = tmp_path / "dataset"
    ExportConfig(out=out, data=data, format="psych-ds").run()
    good = (out / "data" / "study-smoke_data.csv").read_text()
    meta_path = out / "dataset_description.json"
    meta = json.loads(meta_path.read_text())

    (out / "data" / "study-smoke_data.csv").rename(out / "data" / "smoke.csv")
    assert any("FILENAME_KEYWORD_FORMATTING_ERROR" in p for p in psychds.check_dataset(out))
    (out / "data" / "smoke.csv").rename(out / "data" / "lab-x_data.csv")
    assert any("FILENAME_UNOFFICIAL_KEYWORD_ERROR" in p for p in psychds.check_dataset(out))
    (out / "data" / "lab-x_data.csv").unlink()
    (out / "data" / "study-smoke_data.csv").write_text(good.replace("participant,", "pid,", 1))
    assert any("CSV_COLUMN_MISSING_FROM_METADATA" in p for p in psychds.check_dataset(out))
    (out / "data" / "study-smoke_data.csv").write_text(good + "P009,1\n")
    assert any("CSV_HEADER_LENGTH_MISMATCH" in p for p in psychds.check_dataset(out))
    (out / "data" / "study-smoke_data.csv").write_text(good)
    meta_path.write_text(json.dumps({**meta, "@type": "Thing", "name": ""}))
    found = psychds.check_dataset(out)
    assert any("INCORRECT_DATASET_TYPE" in p for p in found)
    assert any("JSON_KEY_REQUIRED: name" in p for p in found)
    meta_path.write_text(json.dumps(meta))
    assert psychds.check_dataset(out) == []
