"""The open study link and the device check in a real browser (headless Debian Chromium,
playwright) against the real in-process server: an arrival from the recruiting platform creates
P001 and the page's address becomes their own link; the same ID again resumes them; a link
without the ID says so; the device check passes at 1280 x 720 and screens out (with the
platform's code) a participant without a keyboard; the survey submitted is the end, with the
platform's code on the page at once. The recruiting ID never reaches events.jsonl or an export.

``STUDY_SCREENSHOTS=1`` also writes the device check's pages to docs/screenshots/
(``test_screenshots_of_the_device_check``).
"""

from __future__ import annotations

import time
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import pytest
from helpers import (
    DONE_URL,
    RECRUITMENT,
    REPO,
    SMOKE,
    answer_group,
    click,
    drive_to,
    running_app,
    wait_for,
)

from study_server.experimenter.commands import export_csv
from study_server.server import recruitment_ids
from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_events
from study_server.server.storage import ParticipantStore

pytestmark = pytest.mark.browser

PID = "5f3c1a2b9d8e7f6a5b4c3d2e"
# No bar on frames or round trips: a software-rendered page on a loaded test machine draws a
# few frames a second (2.6 measured at load 23) and answers in 0.3 to 0.8 s; the viewport decides
# the verdict here, tests/test_recruitment.py tests every threshold.
DEVICE = "\n[device]\nmin_fps = 0\nmax_rtt_p95_ms = 60000\nmin_viewport = [{w}, {h}]\n"


def protocol_with(tmp_path: Path, extra: str):
    folder = tmp_path / "protocols"
    folder.mkdir(exist_ok=True)
    path = folder / "open.toml"
    path.write_text(SMOKE.read_text(encoding="utf-8") + extra, encoding="utf-8")
    return load_protocol(path, root=REPO)


def study_link(app, **params: str) -> str:
    return app.url() + "?" + "&".join(f"{k}={v}" for k, v in {"study": "smoke", **params}.items())


def modal_text(page) -> str:
    page.locator(".mantine-Modal-content").last.wait_for(timeout=60_000)
    return page.locator(".mantine-Modal-content").last.inner_text()


def own_token(page) -> str | None:
    query = parse_qs(urlparse(page.url).query)
    return query["p"][0] if list(query) == ["p"] else None


def no_recruiting_id_outside_the_mapping(data: Path) -> None:
    for path in data.rglob("*"):
        if path.is_file() and path.name != recruitment_ids.RECRUITMENT_IDS:
            assert PID.encode() not in path.read_bytes(), path
    assert PID not in export_csv(data)


def test_open_link_creates_the_participant_and_the_same_id_resumes_them(page, tmp_path):
    protocol = protocol_with(tmp_path, RECRUITMENT)
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    with running_app(protocol, data) as app:
        page.goto(study_link(app, PROLIFIC_PID=PID, STUDY_ID="s1", SESSION_ID="x1"))
        page.get_by_role("button", name="I agree").wait_for(timeout=60_000)
        assert [r.id for r in store.list()] == ["P001"]
        assert "P001" in modal_text(page)
        # The address is now their own link, the recruiting parameters gone.
        token = wait_for(lambda: own_token(page), 10, "the page's address to become ?p=<token>")
        assert store.by_token(token).id == "P001"
        click(page, "I agree")
        wait_for(lambda: store.status("P001") == "instructions", 20, "consent recorded")
        page.reload()  # their own link resumes them
        page.get_by_role("button", name="Start practice").wait_for(timeout=60_000)

        # The platform's link again, in another window: the same participant, never a second.
        other = page.context.new_page()
        other.goto(study_link(app, PROLIFIC_PID=PID, STUDY_ID="s1", SESSION_ID="x2"))
        other.get_by_role("button", name="Start practice").wait_for(timeout=60_000)
        assert "P001" in other.get_by_text("Participant ID").first.inner_text()
        assert [r.id for r in store.list()] == ["P001"]
        page.get_by_text("Opened in another window").first.wait_for(timeout=30_000)
    assert recruitment_ids.lookup(data, "smoke", PID) == "P001"
    no_recruiting_id_outside_the_mapping(data)


def test_a_study_link_without_the_id_says_so_and_creates_nobody(page, tmp_path):
    protocol = protocol_with(tmp_path, RECRUITMENT)
    data = tmp_path / "participants"
    with running_app(protocol, data) as app:
        page.goto(study_link(app))
        assert "This study link is incomplete" in modal_text(page)
        assert "PROLIFIC_PID" in modal_text(page)
        page.goto(study_link(app, PROLIFIC_PID="not-a-prolific-id"))
        page.get_by_text("This study link is incomplete").first.wait_for(timeout=60_000)
        page.goto(app.url() + f"?study=another&PROLIFIC_PID={PID}")
        page.get_by_text("This study link is not open").first.wait_for(timeout=60_000)
    assert ParticipantStore(data).list() == []


def test_device_check_passes_at_1280x720_then_consent(page, tmp_path):
    protocol = protocol_with(tmp_path, RECRUITMENT + DEVICE.format(w=1024, h=640))
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    with running_app(protocol, data) as app:
        page.goto(study_link(app, PROLIFIC_PID=PID))
        page.get_by_text("press any key").first.wait_for(timeout=60_000)  # not "Connecting..."
        assert store.status("P001") == "device_check"
        time.sleep(0.5)
        page.keyboard.press("Space")
        page.get_by_role("button", name="I agree").wait_for(timeout=60_000)
    events = read_events(store.dir("P001"))
    check = next(e for e in events if e["type"] == "device_check")
    assert check["passed"], check
    assert check["viewport"] == [1280, 720] and check["keyboard"] and check["key"] == "Space"
    assert check["pings"] >= 15 and check["rtt_p95_ms"] >= check["rtt_median_ms"] > 0
    assert check["fps"] > 0 and check["frames"] > 0 and "Chrome" in check["ua"]
    # Its round trips are in device_check, not one browser_rtt event each.
    assert not [e for e in events if e["type"] == "browser_rtt" and e["seq"] < check["seq"]]
    phases = [e["phase"] for e in events if e["type"] == "phase"]
    assert phases == ["device_check", "consent"]


def test_device_check_screens_out_without_a_keyboard_with_the_platform_code(page, tmp_path):
    protocol = protocol_with(tmp_path, RECRUITMENT + DEVICE.format(w=1024, h=640))
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    with running_app(protocol, data) as app:
        page.goto(study_link(app, PROLIFIC_PID=PID))
        page.get_by_text("press any key").first.wait_for(timeout=60_000)
        click(page, "I have no keyboard")
        click(page, "Yes, I have no keyboard")
        page.get_by_text("SCREEN01").first.wait_for(timeout=60_000)
        text = modal_text(page)
        assert "it needs a physical keyboard" in text and "I agree" not in text
        link = page.get_by_role("link", name="return to Prolific")
        assert link.get_attribute("href") == f"{DONE_URL}?cc=SCREEN01"
        wait_for(lambda: store.status("P001") == "screened_out", 20, "screened out recorded")
        page.reload()  # their own link: the same page and code, no session again
        page.get_by_text("SCREEN01").first.wait_for(timeout=60_000)
    events = read_events(store.dir("P001"))
    check = next(e for e in events if e["type"] == "device_check")
    assert not check["passed"] and check["reasons"] == ["no physical keyboard (no key press)"]
    assert [e["phase"] for e in events if e["type"] == "phase"] == ["device_check", "screened_out"]


def test_screenshots_of_the_device_check(new_page, tmp_path, screenshot):
    """The check page asking for a key press, the page asking for a bigger window under a
    protocol asking for one, the confirmation "I have no keyboard" asks for, then the
    screen-out page with its code, at the other screenshots' 1280 x 800."""
    protocol = protocol_with(tmp_path, RECRUITMENT + DEVICE.format(w=1600, h=1000))
    data = tmp_path / "participants"
    page = new_page(1280, 800)
    with running_app(protocol, data) as app:
        page.goto(study_link(app, PROLIFIC_PID=PID))
        page.get_by_text("press any key").first.wait_for(timeout=60_000)  # not "Connecting..."
        assert "Connecting" not in modal_text(page)
        screenshot(page, "00_device_check")
        time.sleep(0.5)
        page.keyboard.press("Space")
        page.get_by_text("window is too small").first.wait_for(timeout=60_000)
        screenshot(page, "00_device_check_window_too_small")
        click(page, "I have no keyboard")
        page.get_by_text("Are you sure you have none?").first.wait_for(timeout=30_000)
        screenshot(page, "00_device_check_no_keyboard")
        click(page, "Yes, I have no keyboard")
        page.get_by_text("SCREEN01").first.wait_for(timeout=60_000)
        assert "it needs a physical keyboard" in modal_text(page)
        page.get_by_role("link", name="return to Prolific").wait_for()
        screenshot(page, "00_screened_out")
    assert ParticipantStore(data).status("P001") == "screened_out"


def test_a_participant_who_closes_the_page_after_the_survey_has_finished_with_the_code(
    new_page, tmp_path, screenshot
):
    """Issue 27: the survey submitted on the page is the end. The page shows the debrief, the ID
    and the platform's code and link at once, goes nowhere by itself, and a participant who
    closes it there is done: ``analyze`` counts them complete. Their own link shows the same
    page again, whose button takes them back to the platform."""
    from study_server.evaluation.report import AnalyzeConfig, analyze

    # A software-rendered page draws too few frames for the default quality rules: off here.
    lax = "\n[quality]\nmin_fps = 0.0\nmax_rtt_p95_ms = 1e9\nmax_excluded_pct = 100.0\n"
    protocol = protocol_with(tmp_path, RECRUITMENT + lax)
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    page = new_page(1280, 800)
    with running_app(protocol, data) as app:
        page.goto(study_link(app, PROLIFIC_PID=PID))
        page.get_by_role("button", name="I agree").wait_for(timeout=60_000)
        session = wait_for(lambda: app.client_for("P001"), 30, "the page to attach").session
        drive_to(session, "survey", 180.0, page=False)
        page.get_by_text("Questionnaire").first.wait_for(timeout=30_000)
        for n in range(len(session.view().survey)):
            answer_group(page, n, 1 + n % 7)
        time.sleep(0.3)  # the last answer recorded before the submit
        click(page, "Submit answers")
        page.get_by_text("C1A2B3C4").first.wait_for(timeout=30_000)
        text = modal_text(page)
        assert "Here is what it was about" in text and "P001" in text  # the debrief, the ID
        assert "Finish" not in text
        link = page.get_by_role("link", name="Return to Prolific")
        assert link.get_attribute("href") == f"{DONE_URL}?cc=C1A2B3C4"
        assert store.status("P001") == "done"  # before any click
        screenshot(page, "09_done_with_the_code")
        token = own_token(page)
        time.sleep(2.0)
        assert page.url.startswith(app.url()), page.url  # no redirect away from the debrief
        page.close()  # the participant closes the page here

        again = new_page(1280, 800)
        again.route(f"{DONE_URL}*", lambda route: route.fulfill(
            status=200, content_type="text/html", body="<p>Submission complete</p>"
        ))  # fmt: skip
        again.goto(app.url(token))
        again.get_by_text("C1A2B3C4").first.wait_for(timeout=60_000)
        click(again, "Return to Prolific")
        again.wait_for_url(lambda url: url.startswith(DONE_URL), timeout=30_000)
        assert parse_qs(urlparse(again.url).query) == {"cc": ["C1A2B3C4"]}
    events = read_events(store.dir("P001"))
    assert [e["phase"] for e in events if e["type"] == "phase"][-2:] == ["survey", "done"]
    assert store.status("P001") == "done"
    no_recruiting_id_outside_the_mapping(data)
    out = tmp_path / "report"
    analyze(AnalyzeConfig(out=out, data=data, simulation=tmp_path / "none.csv"))
    text = (out / "report.md").read_text(encoding="utf-8")
    assert "- Included: P001." in text, text
