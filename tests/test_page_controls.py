"""Nothing on the participant's page to break, in a real browser (headless Debian Chromium,
playwright) against the real in-process server: viser's own settings button (its developer
panel: the server's address, Save Canvas, Dev Settings, the scene tree whose one click hid the
lander for the rest of the session) is out of reach on every page, a break and an episode
included. Before: the button sat beside the panel's title and every one of them was a click
away."""

from __future__ import annotations

import pytest
from helpers import click, running_app, shipped_smoke, wait_for

from study_server.server.storage import ParticipantStore

pytestmark = pytest.mark.browser

# What viser's developer panel shows; none of it may ever be visible to a participant.
DEV_PANEL = ("Save Canvas", "Dev Settings", "Edit props for")
# Everything a participant can click or focus outside the study's own window (the modal).
REACHABLE = """() => Array.from(document.querySelectorAll(
  'button, [role=button], a[href], input, select, textarea, [tabindex]'
)).filter(e => !e.closest('.mantine-Modal-content') && e.offsetParent !== null
  && getComputedStyle(e).visibility !== 'hidden'
).map((e, i) => {
  e.setAttribute('data-reach', String(i));
  return e.getAttribute('aria-label') || e.textContent.trim() || e.className.toString();
})"""


def dev_panel_shown(page) -> list[str]:
    return [
        text
        for text in DEV_PANEL
        if any(el.is_visible() for el in page.get_by_text(text).all())
        or any(el.is_visible() for el in page.locator(f'[aria-label^="{text}"]').all())
    ]


def click_everything_reachable(page) -> list[str]:
    """Click whatever a participant could click outside the modal (shown, and not covered by
    the modal's overlay) but the dock's own collapse handle (it only folds the panel away);
    what could be clicked."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    clicked = []
    for i, label in enumerate(page.evaluate(REACHABLE)):
        target = page.locator(f'[data-reach="{i}"]')
        try:
            target.click(timeout=2_000, trial=True)  # actionable: visible, enabled, on top
        except PlaywrightTimeout:
            continue
        clicked.append(label)
        if label != "Collapse panel area":
            target.click(timeout=5_000)
    return clicked


def test_viser_developer_controls_are_out_of_reach_on_every_page(page, tmp_path):
    protocol = shipped_smoke()
    data = tmp_path / "participants"
    _, token = ParticipantStore(data).create(protocol)
    with running_app(protocol, data) as app:
        page.goto(app.url(token))
        page.get_by_role("button", name="I agree").wait_for(timeout=60_000)
        session = wait_for(lambda: app.client_for("P001"), 30, "the page to attach").session
        reachable = click_everything_reachable(page)
        assert dev_panel_shown(page) == []
        assert set(reachable) <= {"Collapse panel area"}, reachable
        click(page, "I agree")
        click(page, "Start practice")
        wait_for(lambda: session.view().can_start, 60, "the first episode to be ready")
        assert set(click_everything_reachable(page)) <= {"Collapse panel area"}  # the break
        assert dev_panel_shown(page) == []
        page.keyboard.press("Space")
        wait_for(lambda: session.view().phase == "playing", 30, "the episode to start")
        reachable = click_everything_reachable(page)  # in play: no modal over the panel
        assert dev_panel_shown(page) == []
        assert set(reachable) <= {"Collapse panel area"}, reachable
        assert page.locator(".tabler-icon-adjustments").evaluate_all(
            "els => els.every(e => e.closest('button').offsetParent === null)"
        )
