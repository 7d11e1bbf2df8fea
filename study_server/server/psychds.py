"""``export --format psych-ds``: the episodes as a Psych-DS dataset, and its check against the
specification's rules.

Layout (Psych-DS 1.0: https://psychds-docs.readthedocs.io)::

    <out>/dataset_description.json    schema.org Dataset: name, description, variableMeasured
                                      (one PropertyValue per column, with its description)
    <out>/data/study-<name>_data.csv  one per protocol: the rows `export` writes (its columns)

``check_dataset`` applies the rules of the Psych-DS validator's schema (psych-ds/psychds-
validator ``src/setup/defaultSchema.json``: the required ``data`` folder and metadata file, its
JSON-LD ``@context`` and ``@type``, the required fields, datafile names in keyword format with the
official keywords only, CSV header and row lengths, and every column listed in
``variableMeasured`` and nothing else). The JavaScript validator itself is not in the npm
registry (``npm view psychds-validator``: 404, 2026-12-25), so the tests run this check.
"""

from __future__ import annotations

import csv
import io
import json
import re
from pathlib import Path

from study_server.writes import atomic_write_bytes

SCHEMA_ORG = "http://schema.org/"
KEYWORDS = ("study", "site", "subject", "session", "task", "condition", "trial", "stimulus",
            "description")  # fmt: skip
DATAFILE_RE = re.compile(r"([a-z]+-[a-zA-Z0-9]+)(_[a-z]+-[a-zA-Z0-9]+)*_data\.csv")
REQUIRED = ("name", "description", "variableMeasured")

# What each exported column holds (export's EXPORT_COLUMNS; tests check the two agree).
COLUMNS = {
    "participant": "Pseudonymous participant id (P001, ...)",
    "block": "Block number: 0 is practice (no copilot), then one block per copilot",
    "condition": "The copilot's condition in the protocol (empty in practice)",
    "copilot_label": "The neutral name the participant saw for that copilot (A, B)",
    "episode": "Episode number within the block, from 1",
    "attempt": "Attempt at that episode (an aborted attempt is replayed and never a row)",
    "outcome": "How the episode ended: success (landed), crash, off_screen, asleep_off_pad, "
    "timeout",
    "steps": "Steps played (50 per second)",
    "return": "The episode's summed task reward",
    "copilot_sha256": "sha256 of the copilot network that flew the episode",
    "episode_key": "Episode key, b<block>e<episode>a<attempt>: names its recording files",
    "seed": "The environment's seed for the episode",
    "fps": "Frames per second the participant's page drew during the episode",
    "fps_ms": "Milliseconds of page time the frame rate covers; 0 when the page reported but "
    "the episode ended before its first frame report (frame rate unknown)",
    "rtt_median_ms": "Median round-trip time page to server during the episode (ms)",
    "rtt_p95_ms": "95th percentile of those round-trip times (ms)",
    "rtt_samples": "How many round trips were timed",
    "key_messages": "Key messages the page sent during the episode",
    "hidden_ms": "How long the page was hidden during the episode (ms)",
    "disconnects": "Times the page's connection was lost during the episode",
    "protocol_name": "The protocol the participant ran",
    "protocol_sha256": "sha256 of that protocol file",
}


def _value(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]", "", name) or "study"


def write_dataset(out: Path, columns: tuple[str, ...], rows: list[dict], title: str) -> list[Path]:
    """Write the dataset under ``out`` (created; files replaced atomically); the files written."""
    missing = [c for c in columns if c not in COLUMNS]
    if missing:
        raise ValueError(f"no Psych-DS description for the columns {missing}")
    by_study: dict[str, list[dict]] = {}
    for row in rows:
        by_study.setdefault(_value(str(row.get("protocol_name") or "")), []).append(row)
    (out / "data").mkdir(parents=True, exist_ok=True)
    written = []
    description = {
        "@context": SCHEMA_ORG,
        "@type": "Dataset",
        "name": title,
        "description": "One row per finished episode of a human-in-the-loop shared-control study "
        "(Lunar Lander with a DQN copilot; Du et al. 2020, AvE: Assistance via Empowerment), "
        "exported by study-server from the participants' event logs. Participants are "
        "pseudonymous; recruiting IDs are never part of it.",
        "schemaVersion": "Psych-DS 1.0.0",
        "variableMeasured": [
            {"@type": "PropertyValue", "name": c, "description": COLUMNS[c]} for c in columns
        ],
    }
    path = out / "dataset_description.json"
    atomic_write_bytes(path, (json.dumps(description, indent=2) + "\n").encode("utf-8"))
    written.append(path)
    for study, study_rows in sorted(by_study.items()):
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(columns), lineterminator="\n")
        w.writeheader()
        for row in study_rows:
            w.writerow({k: "" if row.get(k) is None else row.get(k) for k in columns})
        path = out / "data" / f"study-{study}_data.csv"
        atomic_write_bytes(path, buf.getvalue().encode("utf-8"))
        written.append(path)
    return written


def check_dataset(root: Path) -> list[str]:
    """Every error of ``root`` under the Psych-DS schema's rules (see the module docstring)."""
    problems: list[str] = []
    meta_path = root / "dataset_description.json"
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return ["MISSING_DATASET_DESCRIPTION: dataset_description.json"]
    except (ValueError, UnicodeDecodeError):
        return ["JSON_INVALID: dataset_description.json"]
    if not isinstance(meta, dict):
        return ["INVALID_JSONLD_FORMATTING: dataset_description.json is not an object"]
    context = meta.get("@context")
    if context not in (SCHEMA_ORG, "https://schema.org/", "https://schema.org"):
        problems.append(f"UNKNOWN_NAMESPACE: @context {context!r}")
    if meta.get("@type") != "Dataset":
        problems.append(f"INCORRECT_DATASET_TYPE: @type {meta.get('@type')!r}")
    for key in REQUIRED:
        if not meta.get(key):
            problems.append(f"JSON_KEY_REQUIRED: {key}")
    names = set()
    for v in meta.get("variableMeasured") or []:
        if isinstance(v, str):
            names.add(v)
        elif isinstance(v, dict) and v.get("@type") == "PropertyValue" and v.get("name"):
            names.add(v["name"])
        else:
            problems.append(f"OBJECT_TYPE_MISSING: variableMeasured item {v!r}")
    data = root / "data"
    if not data.is_dir():
        return problems + ["MISSING_DATA_DIRECTORY: data/"]
    files = sorted(p for p in data.rglob("*.csv"))
    if not files:
        problems.append("MISSING_REQUIRED_ELEMENT: no data file in data/")
    for path in files:
        rel = path.relative_to(root)
        if not DATAFILE_RE.fullmatch(path.name):
            problems.append(f"FILENAME_KEYWORD_FORMATTING_ERROR: {rel}")
            continue
        for pair in path.name[: -len("_data.csv")].split("_"):
            if pair.split("-", 1)[0] not in KEYWORDS:
                problems.append(f"FILENAME_UNOFFICIAL_KEYWORD_ERROR: {rel}: {pair}")
        problems.extend(_check_csv(path, rel, names))
    return problems


def _check_csv(path: Path, rel: Path, names: set[str]) -> list[str]:
    try:
        rows = list(csv.reader(io.StringIO(path.read_text(encoding="utf-8"))))
    except (csv.Error, UnicodeDecodeError) as e:
        return [f"CSV_FORMATTING_ERROR: {rel}: {e}"]
    if not rows or not rows[0]:
        return [f"CSV_HEADER_MISSING: {rel}"]
    header, out = rows[0], []
    if any(len(r) != len(header) for r in rows[1:]):
        out.append(f"CSV_HEADER_LENGTH_MISMATCH: {rel}")
    unlisted = [c for c in header if c not in names]
    if unlisted:
        out.append(f"CSV_COLUMN_MISSING_FROM_METADATA: {rel}: {unlisted}")
    if "row_id" in header:
        i = header.index("row_id")
        ids = [r[i] for r in rows[1:] if len(r) > i]
        if len(set(ids)) != len(ids):
            out.append(f"ROWID_VALUES_NOT_UNIQUE: {rel}")
    return out
