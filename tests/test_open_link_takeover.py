"""Nobody takes over someone else's session through the open link: a later arrival of a
recruiting ID resumes its participant only with the platform's session ID of the first arrival
(SESSION_ID: one per person's submission) or the secret cookie set in the first arrival's
browser; anyone else reads that the session is open elsewhere, logged once and never with the
ID. Without a browser (OpenLink) and in real browsers (two contexts: no shared cookies)."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
from helpers import REPO, SMOKE, click, running_app, wait_for

from study_server.server import recruitment_ids
from study_server.server.open_link import OpenLink
from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore

PID = "5f3c1a2b9d8e7f6a5b4c3d2e"
RECRUITMENT = """
[recruitment]
platform = "prolific"
completion_url = "https://complete.example/done?cc={code}"
completion_code = "C1A2B3C4"
"""


def protocol_with(tmp_path: Path, extra: str = RECRUITMENT):
    folder = tmp_path / "protocols"
    folder.mkdir(exist_ok=True)
    path = folder / "open.toml"
    path.write_text(SMOKE.read_text(encoding="utf-8") + extra, encoding="utf-8")
    return load_protocol(path, root=REPO)


def q(session: str | None, rid: str = PID) -> dict[str, str]:
    out = {"study": "smoke", "PROLIFIC_PID": rid, "STUDY_ID": "s1"}
    if session is not None:
        out["SESSION_ID"] = session
    return out


def test_only_the_first_arrivals_session_or_cookie_resumes_and_a_refusal_is_logged_once(
    tmp_path, caplog
):
    protocol = protocol_with(tmp_path)
    store = ParticipantStore(tmp_path / "participants")
    link = OpenLink(store, protocol)
    first = link.arrive(q("sessA"))
    assert first.kind == "created" and len(first.cookie) >= 32
    entry = recruitment_ids.read_ids(store.root)["smoke"][PID]
    assert first.cookie not in str(entry) and len(entry["cookie_sha256"]) == 64  # a hash only
    with caplog.at_level(logging.WARNING):
        assert link.arrive(q("sessB")).kind == "elsewhere"
        assert link.arrive(q(None)).kind == "elsewhere"
        assert link.arrive(q("sessB"), cookie="forged-" + first.cookie[7:]).kind == "elsewhere"
    refusals = [r.getMessage() for r in caplog.records if "refused to resume" in r.getMessage()]
    assert len(refusals) == 1 and "P001" in refusals[0] and PID not in refusals[0]
    assert link.arrive(q("sessA")).record.id == "P001"  # the platform's link re-opened
    assert link.arrive(q("sessB"), cookie=first.cookie).record.id == "P001"  # their browser
    assert [r.id for r in store.list()] == ["P001"]
    # An entry from before the session and cookie were kept has nothing to check: as before.
    with store.locked():
        recruitment_ids.add(store.root, "smoke", "0123456789abcdef01234567", "P001", {})
    assert link.arrive(q("any", "0123456789abcdef01234567")).kind == "resumed"


@pytest.mark.browser
def test_a_second_browser_with_the_same_id_and_another_session_is_refused_and_the_first_goes_on(
    new_page, tmp_path, caplog
):
    protocol = protocol_with(tmp_path)
    data = tmp_path / "participants"
    store = ParticipantStore(data)

    def link(app, session: str) -> str:
        return app.url() + "?" + "&".join(f"{k}={v}" for k, v in q(session).items())

    with running_app(protocol, data) as app, caplog.at_level(logging.WARNING):
        first = new_page()
        first.goto(link(app, "x1"))
        first.get_by_role("button", name="I agree").wait_for(timeout=60_000)
        wait_for(lambda: "?p=" in first.url, 10, "the page's address to become ?p=<token>")
        intruder = new_page()  # another browser: no cookie of the first
        intruder.goto(link(app, "x2"))
        intruder.get_by_text("This session is already open in another browser").first.wait_for(
            timeout=60_000
        )
        assert "I agree" not in intruder.content()
        # The first goes on, undisturbed.
        click(first, "I agree")
        wait_for(lambda: store.status("P001") == "instructions", 20, "consent recorded")
        first.get_by_role("button", name="Start practice").wait_for(timeout=60_000)
        # The first browser through the open link again, even with another session: its cookie.
        again = first.context.new_page()
        again.goto(link(app, "x3"))
        again.get_by_role("button", name="Start practice").wait_for(timeout=60_000)
        intruder.goto(link(app, "x4"))  # refused again, not logged again
        intruder.get_by_text("This session is already open in another browser").first.wait_for(
            timeout=60_000
        )
    assert [r.id for r in store.list()] == ["P001"]
    refusals = [r.getMessage() for r in caplog.records if "refused to resume" in r.getMessage()]
    assert len(refusals) == 1 and PID not in refusals[0]
