"""The comparison items' direction, counterbalanced: half the participants read "copilot {noemp}
to copilot {emp}", and `analyze` maps every answer to "favours emp".

End to end on real sessions (``ParticipantStore.create`` assigns the direction, the real
``Session`` plays the smoke protocol on an accelerated clock and records each answer as the page
sends it), then the real ``analyze`` on the folder.
"""

from __future__ import annotations

import csv
import json

import pytest
from helpers import REPO, SMOKE, drive_to

from study_server.copilot.full_pilot import make_pilot
from study_server.evaluation.report import AnalyzeConfig, analyze
from study_server.server.game_loop import AcceleratedClock, PilotKeys
from study_server.server.protocol import load_protocol, reverse_slots
from study_server.server.registry import SessionRegistry
from study_server.server.storage import ParticipantStore, choose_comparison_reversed

FULL_PILOT = REPO / "checkpoints" / "full_pilot.pt"
# How much each participant favours the empowerment copilot, per comparison item (1..7).
FAVOUR_EMP = [{"prefer": 6, "more_successful": 7}, {"prefer": 5, "more_successful": 3}]


def _answer(session, record, favour: dict[str, int]) -> dict[str, int]:
    """Answer as a participant who favours emp by ``favour`` would, reading each item as shown."""
    cond_of = {label: cond for cond, label in record.labels.items()}
    for it in session.view().survey:
        if it.about is not None:
            value = 4
        else:  # the copilot the participant reads first is the one a high answer favours
            first = min(cond_of, key=lambda lab: it.text.find(f"copilot {lab}"))
            v = favour[it.id]
            value = v if cond_of[first] == "emp" else it.scale + 1 - v
        assert session.answer_survey(it.id, value)  # as the page sends each click
    return dict(session.view().survey_answers)


def test_both_comparison_directions_are_analysed_as_favouring_emp(tmp_path):
    protocol = load_protocol(SMOKE)
    assert protocol.counterbalance_comparison  # on by default
    store = ParticipantStore(tmp_path / "participants")
    registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
    records = []
    try:
        for favour in FAVOUR_EMP:
            record, token = store.create(protocol)
            records.append(record)
            session = registry.get(token, keys=PilotKeys(make_pilot("noop", FULL_PILOT, 0)))
            drive_to(session, "survey")
            answers = _answer(session, record, favour)
            assert session.submit_survey(answers)
            assert session.view().phase == "done"
    finally:
        registry.close_all()

    # One participant of each direction, recorded at creation, in participant.json and the
    # survey as shown.
    assert sorted(r.comparison_reversed for r in records) == [False, True]
    for r in records:
        pdir = store.dir(r.id)
        assert json.loads((pdir / "participant.json").read_text())["comparison_reversed"] is (
            r.comparison_reversed
        )
        survey = json.loads((pdir / "survey.json").read_text())
        assert survey["comparison_reversed"] is r.comparison_reversed
        prefer = next(it for it in survey["items"] if it["id"] == "prefer")
        assert prefer["reversed"] is r.comparison_reversed
        emp, noemp = r.labels["emp"], r.labels["noemp"]
        first, second = (noemp, emp) if r.comparison_reversed else (emp, noemp)
        assert prefer["text"].index(f"copilot {first}") < prefer["text"].index(f"copilot {second}")
    reversed_one = next(i for i, r in enumerate(records) if r.comparison_reversed)
    raw = json.loads((store.dir(records[reversed_one].id) / "survey.json").read_text())["answers"]
    assert raw["prefer"] == 8 - FAVOUR_EMP[reversed_one]["prefer"]  # as answered, mirrored

    out = tmp_path / "report"
    analyze(AnalyzeConfig(out=out, data=store.root, simulation=tmp_path / "none.csv"))
    with open(out / "table4_comparison.csv", newline="") as f:
        rows = {r["item"]: r for r in csv.DictReader(f)}
    for item in ("prefer", "more_successful"):
        want = sum(f[item] for f in FAVOUR_EMP) / len(FAVOUR_EMP)
        assert rows[item]["favours"] == "emp" and rows[item]["n"] == "2"
        assert rows[item]["mean"] == f"{want:.2f}", (item, rows[item])
    pooled = [v for f in FAVOUR_EMP for v in f.values()]
    assert rows["all"]["mean"] == f"{sum(pooled) / len(pooled):.2f}"


def test_reversed_template_swaps_the_two_slots_only():
    text = "I preferred the assistance from copilot {emp} to copilot {noemp}."
    assert (
        reverse_slots(text) == "I preferred the assistance from copilot {noemp} to copilot {emp}."
    )
    assert reverse_slots("{{literal}} {a} vs {b}") == "{{literal}} {b} vs {a}"


@pytest.mark.parametrize("enabled", [True, False])
def test_directions_are_balanced_within_each_order(enabled, tmp_path):
    protocol = load_protocol(SMOKE)
    if not enabled:
        import dataclasses

        protocol = dataclasses.replace(protocol, counterbalance_comparison=False)
    store = ParticipantStore(tmp_path)
    cells = [
        (r.order, r.comparison_reversed) for r, _ in (store.create(protocol) for _ in range(8))
    ]
    if enabled:  # every (order, direction) cell twice
        assert sorted(cells) == sorted([(o, d) for o in protocol.orders() for d in (0, 1)] * 2)
        assert cells[0][1] != cells[1][1]  # two participants already see both directions
    else:
        assert not any(d for _, d in cells)
        assert not choose_comparison_reversed(protocol, 3, protocol.orders()[0], [])
