"""The survey on the page, in a real browser (headless Debian Chromium, playwright) against the
real in-process server: answers kept over a reload and plainly highlighted, the scale's meaning
beside every item, and both directions of the comparison items analysed as the participant meant.
"""

from __future__ import annotations

import csv
import json

import pytest
from helpers import (
    REPO,
    answer,
    click,
    drive_to,
    highlighted,
    modal_text,
    open_session,
    running_app,
    scroller_top,
    wait_for,
)

from study_server.server.recorder import read_events
from study_server.server.storage import ParticipantStore

pytestmark = pytest.mark.browser


def test_survey_answers_survive_a_reload_highlighted_with_the_scale_beside(
    protocol, new_page, tmp_path
):
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    record, token = store.create(protocol)
    page = new_page(1280, 800)
    with running_app(protocol, data) as app:
        session = open_session(page, app, token).session
        drive_to(session, "survey", page=False)
        items = session.view().survey
        page.get_by_text("Questionnaire").first.wait_for(timeout=30_000)
        lo, hi = items[0].anchors
        text = modal_text(page)
        # The scale's meaning beside every item, not only once at the top.
        assert text.count(lo) >= len(items) and text.count(hi) >= len(items), text[:400]

        first = {it.id: 1 + (n * 3) % 7 for n, it in enumerate(items[:3])}
        for n, it in enumerate(items[:3]):
            answer(page, n, first[it.id])
        wait_for(lambda: highlighted(page, items) == first, 10, "the answers highlighted")
        recorded = [e for e in read_events(store.dir(record.id)) if e["type"] == "survey_answer"]
        assert {e["item"]: e["value"] for e in recorded} == first

        # The keyboard scrolls the long questionnaire.
        page.mouse.move(5, 5)
        top = scroller_top(page)
        page.keyboard.press("PageDown")
        wait_for(lambda: scroller_top(page) > top + 100, 5, "PageDown to scroll the survey")

        page.reload()
        page.get_by_text("Questionnaire").first.wait_for(timeout=60_000)
        wait_for(lambda: highlighted(page, items) == first, 20, "the answers back after reload")

        answers = {it.id: 1 + (n * 5) % 7 for n, it in enumerate(items)} | first
        for n, it in enumerate(items[3:], 3):
            answer(page, n, answers[it.id])
        wait_for(lambda: highlighted(page, items) == answers, 20, "every answer highlighted")
        click(page, "Submit answers")
        wait_for(lambda: session.view().phase == "done", 20, "the end")
        page.get_by_text(record.id).first.wait_for()  # the ID the debrief asks them to quote
    survey = json.loads((store.dir(record.id) / "survey.json").read_text())
    assert survey["answers"] == answers


def answer_favouring_emp(page, session, record, want: dict[str, int]) -> None:
    """Answer the survey on the page as a person who favours the empowerment copilot by
    ``want`` would, reading each comparison item as it is shown (the copilot named first is the
    one a high answer favours), and submit, which finishes."""
    items = session.view().survey
    page.get_by_text("Questionnaire").first.wait_for(timeout=30_000)
    shown = modal_text(page)
    cond_of = {label: cond for cond, label in record.labels.items()}
    answers = {}
    for it in items:
        if it.about is not None:
            answers[it.id] = 4
            continue
        assert it.text in shown, it.text
        first = min(cond_of, key=lambda lab, t=it.text: t.find(f"copilot {lab}"))
        v = want[it.id]
        answers[it.id] = v if cond_of[first] == "emp" else it.scale + 1 - v
    for n, it in enumerate(items):
        answer(page, n, answers[it.id])
    wait_for(lambda: highlighted(page, items) == answers, 20, "every answer highlighted")
    click(page, "Submit answers")
    wait_for(lambda: session.view().phase == "done", 20, "the end")


def test_both_comparison_directions_through_the_page_are_analysed_as_favouring_emp(
    protocol, new_page, tmp_path
):
    """Two participants, one per direction of the comparison items, answer on the page;
    analyze maps both to "favours emp" with the means they meant. (A software-rendered headless
    page draws too few frames for the default quality rules: this copy of the smoke protocol
    turns them off, the survey is what is tested.)"""
    from study_server.evaluation.report import AnalyzeConfig, analyze
    from study_server.server.protocol import load_protocol

    lax = tmp_path / "smoke_any_quality.toml"
    lax.write_text(
        protocol.text
        + "\n[quality]\nmin_fps = 0.0\nmax_rtt_p95_ms = 1e9\nmax_excluded_pct = 100.0\n"
    )
    protocol = load_protocol(lax, root=REPO)
    favour = [{"prefer": 6, "more_successful": 7}, {"prefer": 5, "more_successful": 3}]
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    records = []
    with running_app(protocol, data) as app:
        for want in favour:
            record, token = store.create(protocol)
            records.append(record)
            page = new_page(1280, 800)
            session = open_session(page, app, token).session
            drive_to(session, "survey", page=False)
            answer_favouring_emp(page, session, record, want)
            page.context.close()
    assert sorted(r.comparison_reversed for r in records) == [False, True]
    out = tmp_path / "report"
    analyze(AnalyzeConfig(out=out, data=data, simulation=tmp_path / "none.csv"))
    with open(out / "table4_comparison.csv", newline="") as f:
        rows = {r["item"]: r for r in csv.DictReader(f)}
    for item in ("prefer", "more_successful"):
        mean = sum(f[item] for f in favour) / len(favour)
        assert rows[item]["favours"] == "emp" and rows[item]["n"] == "2", rows[item]
        assert rows[item]["mean"] == f"{mean:.2f}", (item, rows[item])
