"""The event log's one vocabulary (study_server/event_log.py) against the data-format page and
against what the code really writes."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from helpers import REPO

from study_server.evaluation.synthetic import (
    full_pilot_checkpoint,
    protocol_root,
    run_bots,
    write_participant,
)
from study_server.event_log import EVENTS, Kind, check_event, fields_table
from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_events
from study_server.server.storage import ParticipantStore

DOC = REPO / "docs" / "data-format.md"


def _events_section() -> str:
    text = DOC.read_text(encoding="utf-8")
    return text[text.index("## events.jsonl") :].split("\n## ", 1)[0]


def test_the_data_format_page_names_exactly_the_kinds_and_fields_of_the_module():
    section = _events_section()
    described = re.findall(r"^\| `([a-z_]+)` \| [^|]+ \| ", section, flags=re.M)
    generated = section.split("<!-- event fields: generated -->\n", 1)[1]
    generated = generated.split("\n<!-- end of event fields -->", 1)[0]
    listed = re.findall(r"^\| `([a-z_]+)` \|", generated, flags=re.M)
    assert sorted(set(described)) == sorted(Kind), "the table of kinds differs from the module"
    assert listed == list(EVENTS), "the list of fields differs from the module's kinds"
    assert generated.strip() == fields_table(), (
        "the fields differ: python -m study_server.event_log"
    )
    for kind, fields in EVENTS.items():  # what the page says each kind has, it has
        row = next(line for line in section.splitlines() if line.startswith(f"| `{kind}` | "))
        named = set(re.findall(r"`([a-z][a-z0-9_]*)`", row.split(" | ", 2)[2]))
        inherited = {f for k in named if k in EVENTS and k != kind for f in EVENTS[Kind(k)]}
        missing = [f for f in fields if f not in named | inherited and f not in _PAGE_FIELDS]
        assert not missing, f"{kind}: the page's row does not name {missing}"
        # ... and what it names as a field (outside its parenthesised notes), the module has.
        said = set(re.findall(r"`([a-z][a-z0-9_]*)`", _outside_parens(row.split(" | ", 2)[2])))
        unknown = [n for n in said - set(fields) - set(EVENTS) if (kind, n) not in _NOT_FIELDS]
        assert not unknown, f"{kind}: the page names {unknown}, the module does not"


# Words in a row that name no field of it: "a participant `bot` created", "except `max_steps`".
_NOT_FIELDS = {("created", "bot"), ("episode_end", "max_steps"), ("episode_aborted", "max_steps")}


def _outside_parens(text: str) -> str:
    out, depth = [], 0
    for ch in text:
        depth += (ch == "(") - (ch == ")" and depth > 0)
        if depth == 0 and ch not in "()":
            out.append(ch)
    return "".join(out)


_PAGE_FIELDS = set(EVENTS[Kind.EPISODE_END]) & set(EVENTS[Kind.EPISODE_ABORTED]) - {
    *EVENTS[Kind.EPISODE_START]
} - {"reason", "steps"}


def test_a_kind_or_field_the_module_lacks_is_a_misfit():
    ok = {"t": 1.0, "seq": 3, "type": "survey_answer", "item": "trust_A", "value": 5}
    assert check_event(ok) == []
    assert [str(m) for m in check_event({**ok, "type": "surprise"})] == [
        "event 3: unknown type 'surprise'"
    ]
    assert [str(m) for m in check_event({**ok, "mood": "good"})] == [
        "event 3: survey_answer: unknown field 'mood'"
    ]
    assert [str(m) for m in check_event({**ok, "value": "5"})] == [
        "event 3: survey_answer: value is str, not int"
    ]
    assert [str(m) for m in check_event({**ok, "value": True})] == [
        "event 3: survey_answer: value is bool, not int"
    ]


def _misfits(data: Path) -> list[str]:
    return [
        f"{log.parent.name} {m}"
        for log in sorted(data.glob("P*/events.jsonl"))
        for e in read_events(log.parent)
        for m in check_event(e)
    ]


def test_everything_a_bot_session_writes_fits_the_vocabulary(tmp_path):
    protocol = protocol_root(tmp_path / "repo", trained=False)
    data = tmp_path / "participants"
    run_bots(protocol, data, [("noisy", 3)], full_pilot_checkpoint(tmp_path))
    kinds = {e["type"] for e in read_events(data / "P001")}
    assert {"created", "phase", "episode_start", "episode_end", "finetune", "survey"} <= kinds
    assert _misfits(data) == []


def test_the_synthetic_writer_writes_the_same_format_or_nothing(tmp_path):
    protocol = load_protocol(protocol_root(tmp_path / "repo", trained=False))
    store = ParticipantStore(tmp_path / "participants")
    outcomes = {c: ["crash"] * 8 for c in ("practice", "emp", "noemp")}
    extra = [
        ("episode_aborted", {"reason": "hidden", "steps": 10, "episode_key": "b1e01a1"}),
        ("browser_connected", {"client": 1, "navigation": "reload"}),
    ]
    write_participant(store, protocol, outcomes, None, stop_after=3, events=extra)
    assert _misfits(store.root) == []
    with pytest.raises(ValueError, match="unknown field 'mood'"):
        write_participant(store, protocol, outcomes, None, stop_after=1,
                          events=[("heartbeat", {"mood": "good"})])  # fmt: skip


def test_the_page_measurements_are_the_page_quality_fields():
    """episode_end and a live episode_aborted carry what PageQuality measured, all of it."""
    from study_server.server.page_quality import FIELDS

    assert set(FIELDS) <= set(EVENTS[Kind.EPISODE_END])
    assert set(FIELDS) <= set(EVENTS[Kind.EPISODE_ABORTED])
