"""The break page warns before the protocol's ``max_break_s`` ends the session, in a real browser
(headless Debian Chromium, playwright) against the real in-process server. Before: the page said
nothing until the session had ended as abandoned."""

from __future__ import annotations

import time

import pytest
from helpers import REPO, SMOKE, click, running_app, wait_for

from study_server.server.protocol import load_protocol
from study_server.server.storage import ParticipantStore
from study_server.web.break_warning import warn_s

pytestmark = pytest.mark.browser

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
        # Timed from the break's own start: on a loaded machine the episode became startable
        # late in the break (the page reports it drawn first), after the warning had come.
        left = session.view().break_left_s
        began = time.monotonic() - (MAX_BREAK_S - left)
        warning = page.locator("#ave-break-warning")
        if left > warn_s(MAX_BREAK_S) + 2:
            assert not warning.is_visible()  # not at the start of the break
        warning.wait_for(state="visible", timeout=60_000)
        shown_after = time.monotonic() - began
        assert "the session ends in" in warning.inner_text()
        assert shown_after < MAX_BREAK_S - 2, shown_after
        assert shown_after > MAX_BREAK_S - warn_s(MAX_BREAK_S) - 5, shown_after
        wait_for(lambda: store.status("P001") == "abandoned", 60, "the break limit")


def test_a_copilot_still_loading_is_named_on_the_break_page_and_the_monitor_row(
    new_page, tmp_path, screenshot
):
    """Issue 27: the first copilot block's copilot is loaded at its break, and its learner waits
    for the C++ pass while the server's warm-up still builds it (~80 s the first time on a
    machine; here the build's own lock is held for as long). Meanwhile the break page says so,
    "Press Space to start" is not shown and Space is ignored, and the monitor's row says
    "copilot loading"; once loaded, both say the episode can start."""
    from study_server.copilot import native
    from study_server.server.live_status import StatusBoard
    from study_server.web.monitor import table_html

    protocol = load_protocol(SMOKE, root=REPO)
    data = tmp_path / "participants"
    _, token = ParticipantStore(data).create(protocol)
    page = new_page(1280, 800)
    with running_app(protocol, data) as app:
        page.goto(app.url(token))
        click(page, "I agree", 90)
        click(page, "Start practice", 90)
        session = wait_for(lambda: app.client_for("P001"), 30, "the page to attach").session
        board = StatusBoard(app.registry)

        def row():
            (r,), _ = board.refresh()
            return r

        with native._lock:  # the build in progress, as the warm-up holds it
            while (v := session.view()).phase != "break" or v.block_index != 1:
                if v.phase == "break" and v.can_start:
                    page.keyboard.press("Space")  # the practice episodes
                time.sleep(0.05)
            wait_for(lambda: session.view().loading, 30, "the copilot loading")
            page.get_by_text("is getting ready").first.wait_for(timeout=30_000)
            text = page.locator(".mantine-Modal-content").last.inner_text()
            assert f"Copilot {v.copilot_label} is getting ready" in text, text
            assert "Press Space" not in text
            screenshot(page, "06_copilot_loading")
            assert row().start == "copilot loading"
            assert ">copilot loading</td>" in table_html([row()], "Active", "active")
            page.keyboard.press("Space")
            time.sleep(1.0)
            assert session.view().phase == "break" and not session.view().can_start
        wait_for(lambda: session.view().can_start, 60, "the copilot loaded")
        page.get_by_text("Press Space to start").first.wait_for(timeout=30_000)
        assert "is getting ready" not in page.locator(".mantine-Modal-content").last.inner_text()
        assert row().start == "ready"
