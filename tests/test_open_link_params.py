"""Issue 27: the open link dropped malformed parameters silently (a payment parameter lost) and
took the last of two IDs. Now any of its own parameters over-long, malformed or given twice gets
the link-incomplete page and one log line, and creates nobody; through the real page too. And
every sentence of the platform's code lines starts with a capital."""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import pytest
from helpers import REPO, SMOKE, running_app

from study_server.server.open_link import OpenLink
from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore
from study_server.web.keys import parse_payload

PID_A = "5f3c1a2b9d8e7f6a5b4c3d2e"
PID_B = "0123456789abcdef01234567"
RECRUITMENT = '\n[recruitment]\nplatform = "prolific"\ncompletion_code = "C1A2B3C4"\n'


def protocol_with(tmp_path: Path):
    path = tmp_path / "protocols" / "x.toml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(SMOKE.read_text(encoding="utf-8") + RECRUITMENT, encoding="utf-8")
    return load_protocol(path, root=REPO, check_files=False)


def hello_query(q: dict) -> dict:
    """The query as the server reads it from a page's hello (keys.js sends a repeat as null)."""
    hello = {"k": "hello", "seq": 1, "t": 1.0, "token": "", "q": q}
    return parse_payload(json.dumps(hello), 0.0).query


@pytest.mark.parametrize(
    ("q", "logged"),
    [
        ({"PROLIFIC_PID": None}, "PROLIFIC_PID given twice or over-long"),
        ({"PROLIFIC_PID": PID_A + "0" * 120}, "PROLIFIC_PID given twice or over-long"),
        ({"STUDY_ID": None}, "STUDY_ID given twice or over-long"),
        ({"STUDY_ID": "x" * 129}, "STUDY_ID given twice or over-long"),
        ({"SESSION_ID": "a b"}, "SESSION_ID malformed (3 characters)"),
        ({"SESSION_ID": ""}, "SESSION_ID malformed (0 characters)"),
        ({"study": None}, "study given twice or over-long"),
    ],
)
def test_a_bad_parameter_of_the_open_link_is_refused_in_one_line(tmp_path, caplog, q, logged):
    store = ParticipantStore(tmp_path / "participants")
    link = OpenLink(store, protocol_with(tmp_path))
    query = hello_query({"study": "smoke", "PROLIFIC_PID": PID_A, "STUDY_ID": "s1", **q})
    with caplog.at_level(logging.INFO, logger="study_server.server.open_link"):
        arrival = link.arrive(query)
    assert (arrival.kind, arrival.id_param) == ("bad_id", "PROLIFIC_PID")
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and logged in lines[0], lines
    assert PID_A not in lines[0]
    assert store.list() == []


def test_good_parameters_still_create_and_others_are_ignored(tmp_path):
    store = ParticipantStore(tmp_path / "participants")
    link = OpenLink(store, protocol_with(tmp_path))
    q = {"study": "smoke", "PROLIFIC_PID": PID_A, "STUDY_ID": "s1", "utm": None, "x": "a b"}
    assert link.arrive(hello_query(q)).kind == "created"  # not ours: not looked at


@pytest.mark.browser
def test_a_link_with_two_ids_shows_the_incomplete_page_and_creates_nobody(page, tmp_path):
    data = tmp_path / "participants"
    with running_app(protocol_with(tmp_path), data) as app:
        page.goto(app.url() + f"?study=smoke&PROLIFIC_PID={PID_A}&PROLIFIC_PID={PID_B}")
        page.get_by_text("This study link is incomplete").first.wait_for(timeout=90_000)
        page.goto(app.url() + f"?study=smoke&PROLIFIC_PID={PID_A}&STUDY_ID={'s' * 150}")
        page.get_by_text("This study link is incomplete").first.wait_for(timeout=90_000)
    assert ParticipantStore(data).list() == []


def test_every_sentence_of_a_code_line_starts_with_a_capital(tmp_path):
    from study_server.web.recruit import PHASE_CODES, code_text

    path = tmp_path / "protocols" / "c.toml"
    path.parent.mkdir()
    kinds = ("screened_out", "withdrawn", "abandoned", "timed_out")
    codes = "".join(f'{k}_code = "{k[:4].upper()}1"\n' for k in kinds)
    path.write_text(
        SMOKE.read_text(encoding="utf-8") + RECRUITMENT
        + 'completion_url = "https://app.prolific.com/submissions/complete?cc={code}"\n' + codes,
        encoding="utf-8",
    )  # fmt: skip
    spec = load_protocol(path, root=REPO, check_files=False).recruitment
    for page in PHASE_CODES:
        text = code_text(spec, page)
        sentences = re.split(r"(?<=\.)\s+", text)
        assert len(sentences) >= 2 and all(s.lstrip("[*")[0].isupper() for s in sentences), text
