"""The survey on the session's side: every answer recorded as it is given and put back after a
server restart, hostile answers refused without a trace, old participant records still read,
and the protocol's comparison keys validated. Real sessions (smoke protocol, accelerated clock),
real files read back.
"""

from __future__ import annotations

import json

import pytest
from helpers import drive_to, new_session, smoke_protocol

from study_server.server.game_loop import AcceleratedClock
from study_server.server.protocol import ProtocolError, load_protocol
from study_server.server.recorder import read_events
from study_server.server.registry import SessionRegistry
from study_server.server.session import Phase
from study_server.server.storage import ParticipantRecord, ParticipantStore
from study_server.server.survey import SurveyError


def test_each_answer_is_recorded_and_comes_back_after_a_server_restart(tmp_path):
    s = new_session(tmp_path)
    pdir, pid = s.pdir, s.participant_id
    try:
        assert not s.answer_survey("A.control", 3)  # not in the survey yet: ignored
        drive_to(s, "survey")
        assert s.answer_survey("A.control", 3)
        assert s.answer_survey("prefer", 6)
        assert s.answer_survey("A.control", 5)  # changed: the latest counts
        assert s.view().survey_answers == {"A.control": 5, "prefer": 6}
    finally:
        s.close()
    recorded = [(e["item"], e["value"]) for e in read_events(pdir) if e["type"] == "survey_answer"]
    assert recorded == [("A.control", 3), ("prefer", 6), ("A.control", 5)]

    # A new server process: the session is rebuilt from the folder, the answers are back.
    protocol = load_protocol(smoke_protocol(tmp_path))
    store = ParticipantStore(tmp_path / "participants")
    registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
    try:
        s2 = registry.session_for(store.load(pid))
        v = s2.view()
        assert v.phase == Phase.SURVEY and v.survey_answers == {"A.control": 5, "prefer": 6}
        answers = {it.id: 4 for it in v.survey} | v.survey_answers
        assert s2.submit_survey(answers)
        assert s2.view().survey_answers == {}  # shown only in the survey
    finally:
        registry.close_all()
    survey = json.loads((pdir / "survey.json").read_text())
    assert survey["answers"]["A.control"] == 5 and survey["answers"]["prefer"] == 6


@pytest.mark.parametrize(
    ("item", "value", "why"),
    [
        ("A.nope", 3, "no such item"),
        ("prefer", 8, "must be 1..7"),
        ("prefer", 0, "must be 1..7"),
        ("prefer", True, "must be 1..7"),
        ("prefer", "5", "must be 1..7"),
        ("x" * 5000, 1, "no such item"),
    ],
)
def test_a_hostile_answer_is_refused_and_leaves_no_trace(item, value, why, tmp_path):
    s = new_session(tmp_path)
    try:
        drive_to(s, "survey")
        before = len(read_events(s.pdir))
        with pytest.raises(SurveyError, match=why) as err:
            s.answer_survey(item, value)
        assert len(str(err.value)) < 200  # one short line, whatever was sent
        assert len(read_events(s.pdir)) == before and s.view().survey_answers == {}
        assert s.answer_survey("prefer", 2)  # the survey goes on
    finally:
        s.close()


def test_a_record_from_before_the_direction_reads_as_written(tmp_path):
    protocol = load_protocol(smoke_protocol(tmp_path))
    record, _ = ParticipantStore(tmp_path / "p").create(protocol)
    d = record.to_json()
    d.pop("comparison_reversed")
    assert ParticipantRecord.from_json(d).comparison_reversed is False
    with pytest.raises(ValueError, match="comparison_reversed"):
        ParticipantRecord.from_json({**d, "comparison_reversed": "yes"})


def test_protocol_title_and_comparison_counterbalancing_keys(tmp_path):
    p = load_protocol(smoke_protocol(tmp_path))
    assert p.page_title == "Lunar Lander study" and p.counterbalance_comparison
    untitled = load_protocol(
        smoke_protocol(tmp_path, **{'title = "Lunar Lander study"': ""}), check_files=False
    )
    assert untitled.page_title == "smoke"
    one_slot = 'text = "I preferred copilot {emp}."'
    with pytest.raises(ProtocolError, match=r"comparison\[0\]\.text: counterbalance_comparison"):
        load_protocol(
            smoke_protocol(
                tmp_path,
                **{
                    'text = "I preferred the assistance from copilot {emp} to copilot {noemp}."': (
                        one_slot
                    )
                },
            )
        )
    off = load_protocol(
        smoke_protocol(
            tmp_path,
            **{
                "counterbalance_comparison = true": "counterbalance_comparison = false",
                'text = "I preferred the assistance from copilot {emp} to copilot {noemp}."': (
                    one_slot
                ),
            },
        )
    )
    assert not off.counterbalance_comparison  # one slot is fine when nothing is swapped
    with pytest.raises(ProtocolError, match="counterbalance_comparison: must be a boolean"):
        load_protocol(
            smoke_protocol(
                tmp_path, **{"counterbalance_comparison = true": "counterbalance_comparison = 1"}
            )
        )
