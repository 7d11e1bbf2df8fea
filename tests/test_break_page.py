"""The break page warns before the protocol's ``max_break_s`` ends the session, in a real browser
(headless Debian Chromium, playwright) against the real in-process server. Before: the page said
nothing until the session had ended as abandoned."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from helpers import click, running_app, wait_for

from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore
from study_server.web.break_warning import warn_s

pytestmark = pytest.mark.browser

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "protocols" / "smoke.toml"
MAX_BREAK_S = 24.0


def test_the_break_page_warns_before_the_break_limit_ends_the_session(page, tmp_path):
    folder = tmp_path / "protocols"
    folder.mkdir()
    path = folder / "short_breaks.toml"
    text = SMOKE.read_text(encoding="utf-8").replace(
        "pause_s = 0.1", f"pause_s = 0.1\nmax_break_s = {MAX_BREAK_S}"
    )
    path.write_text(text, encoding="utf-8")
    protocol = load_protocol(path, root=REPO)
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    _, token = store.create(protocol)
    with running_app(protocol, data) as app:
        page.goto(app.url(token))
        click(page, "I agree", 90)  # a loaded machine draws slowly
        click(page, "Start practice", 90)
        session = wait_for(lambda: app.client_for("P001"), 30, "the page to attach").session
        wait_for(lambda: session.view().can_start, 60, "the first episode to be ready")
        began = time.monotonic()
        warning = page.locator("#ave-break-warning")
        assert not warning.is_visible()  # not at the start of the break
        warning.wait_for(state="visible", timeout=60_000)
        shown_after = time.monotonic() - began
        assert "the session ends in" in warning.inner_text()
        assert shown_after < MAX_BREAK_S - 2, shown_after
        assert shown_after > MAX_BREAK_S - warn_s(MAX_BREAK_S) - 5, shown_after
        wait_for(lambda: store.status("P001") == "abandoned", 60, "the break limit")
