"""What a page says when its link's code cannot be right or the gate closes its connection, in a
real browser (headless Debian Chromium, playwright) against the real in-process server (issue
27): a code longer than any gets the access-code page, not "Connecting..." for ever; the
wrong-code limit gets a page saying why, which its reconnects show again; an episode whose
connection the message-rate limit closed is recorded and explained as that."""

from __future__ import annotations

import dataclasses
import time

import pytest
from helpers import click, running_app, start_practice, wait_for

from study_server.server.recorder import read_events
from study_server.server.storage import ParticipantStore
from study_server.web.keys import MAX_TOKEN_CHARS

pytestmark = pytest.mark.browser


def modal_text(page) -> str:
    page.locator(".mantine-Modal-content").last.wait_for(timeout=60_000)
    return page.locator(".mantine-Modal-content").last.inner_text()


def test_a_code_longer_than_any_gets_the_access_code_page(protocol, new_page, tmp_path, screenshot):
    page = new_page(1280, 800)
    data = tmp_path / "participants"
    ParticipantStore(data).create(protocol)
    assert 5000 > MAX_TOKEN_CHARS
    with running_app(protocol, data) as app:
        page.goto(app.url("Z" * 5000))
        page.get_by_text("longer than any access code").first.wait_for(timeout=60_000)
        text = modal_text(page)
        assert "Access code needed" in text and "Connecting" not in text
        screenshot(page, "refused_code_too_long")
        assert app.gate.refused["token_tries"] == 0  # one wrong try of ten


def test_the_wrong_code_limit_says_why_and_its_reconnects_say_it_again(
    protocol, new_page, tmp_path, screenshot
):
    page = new_page(1280, 800)
    data = tmp_path / "participants"
    ParticipantStore(data).create(protocol)
    with running_app(protocol, data, max_token_tries=3) as app:
        page.goto(app.url("wrong-code-1"))
        page.get_by_text("This link is not recognised").first.wait_for(timeout=60_000)
        first = max(app.clients)
        for code in ("wrong-code-2", "wrong-code-3"):
            page.get_by_role("textbox").first.fill(code)
            click(page, "Continue")
            time.sleep(0.5)
        page.get_by_text("no longer accepts codes").first.wait_for(timeout=30_000)
        assert app.gate.refused["token_tries"] == 1
        # The gate closes the connection; viser's page reconnects by itself, and says it again.
        wait_for(lambda: app.clients and max(app.clients) > first, 60, "the page to reconnect")
        time.sleep(2.0)
        text = modal_text(page)
        assert "no longer accepts codes" in text and "Access code needed" not in text, text
        screenshot(page, "refused_too_many_codes")
        assert app.gate.refused["token_tries"] == 1  # the reconnect tried no code


FLOOD_JS = """(n) => { for (let i = 0; i < n; i++) window.__aveKeys.send({k: "pong", sent: 0}); }"""


def test_an_episode_closed_by_the_message_rate_limit_is_recorded_and_explained_so(
    protocol, new_page, tmp_path, screenshot
):
    page = new_page(1280, 800)
    long = dataclasses.replace(
        protocol, practice=dataclasses.replace(protocol.practice, max_steps=3000)
    )
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    record, token = store.create(long)
    with running_app(long, data, max_messages_per_s=20) as app:
        _, session = start_practice(page, app, token)
        page.keyboard.down("ArrowUp")  # climbing, it cannot land or crash before the flood ends it
        page.evaluate(FLOOD_JS, 400)  # an extension or a script sending far too much
        wait_for(lambda: session.view().phase == "break", 60, "the episode to be aborted")
        page.keyboard.up("ArrowUp")
        page.get_by_text("Your last episode was interrupted").first.wait_for(timeout=60_000)
        text = modal_text(page)
        assert "more messages than the server accepts" in text, text
        assert "the page was closed" not in text
        screenshot(page, "refused_too_many_messages")
    aborted = [e for e in read_events(store.dir(record.id)) if e["type"] == "episode_aborted"]
    assert [e["reason"] for e in aborted] == ["too_many_messages"]
