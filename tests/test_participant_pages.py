"""What a participant sees and does on the pages, in a real browser (headless Debian Chromium,
playwright) against the real in-process server: keyboard scrolling of text pages, their
participant ID, nothing over the play area, an edge marker for a lander above the view, which
block a result belongs to, progress (the survey page: test_survey_page.py).

``STUDY_SCREENSHOTS=1`` also writes docs/screenshots/*.png (what a participant sees at each step)
from ``test_screenshots_of_each_step`` (the ``screenshot`` fixture, tests/conftest.py); without
it the pictures go to a temporary folder.
"""

from __future__ import annotations

import dataclasses
import io
import math
import time

import numpy as np
import pytest
from helpers import (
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

from study_server.lander.env import H, W
from study_server.server.storage import ParticipantStore
from study_server.web.scene import CAMERA_Z, CENTER

pytestmark = pytest.mark.browser

MARKER_RGB = (128, 102, 230)  # the lander's colour (web/scene.py LANDER), the marker's too


def longer_practice(protocol, max_steps: int = 500):
    """The smoke protocol with long practice episodes (a screenshot of a software-rendered page
    takes about a second); the copy keeps the file's sha256, which is fine for the pages."""
    return dataclasses.replace(
        protocol, practice=dataclasses.replace(protocol.practice, max_steps=max_steps)
    )


# ---------------------------------------------------------------- text pages


def test_keyboard_scrolls_text_pages_and_never_clicks_or_moves_the_camera(
    protocol, new_page, tmp_path
):
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    page = new_page(800, 600)
    with running_app(protocol, data) as app:
        session = open_session(page, app, token).session
        page.get_by_role("button", name="I agree").wait_for(timeout=30_000)
        time.sleep(0.5)
        camera = page.evaluate("() => window.__viserMutable.camera.position.toArray()")
        assert scroller_top(page) == 0
        page.keyboard.press("PageDown")
        wait_for(lambda: scroller_top(page) > 50, 5, "PageDown to scroll the consent")
        down = scroller_top(page)
        page.keyboard.press("ArrowUp")
        wait_for(lambda: scroller_top(page) < down, 5, "ArrowUp to scroll back a little")
        page.keyboard.press("Home")
        wait_for(lambda: scroller_top(page) == 0, 5, "Home to scroll to the top")
        page.keyboard.press("Space")  # the focused "I agree" must not be clicked by it
        wait_for(lambda: scroller_top(page) > 50, 5, "Space to scroll")
        page.keyboard.press("ArrowDown")
        time.sleep(0.5)
        assert session.view().phase == "consent"
        assert page.evaluate("() => window.__viserMutable.camera.position.toArray()") == (
            pytest.approx(camera)
        )
        # The ID the consent asks them to quote is on the page.
        assert record.id in modal_text(page)


def test_participant_id_is_shown_and_the_secret_is_called_the_access_code(
    protocol, new_page, tmp_path
):
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    page = new_page(1280, 800)
    with running_app(protocol, data) as app:
        page.goto(app.url())
        page.get_by_text("access code").first.wait_for(timeout=60_000)
        assert "participant code" not in modal_text(page).lower()
        box = page.get_by_role("textbox").first
        box.fill(record.id)  # the ID they were told to quote is not the link's secret
        time.sleep(0.3)
        click(page, "Continue")
        page.get_by_text("is your participant ID").first.wait_for(timeout=10_000)
        assert app.client_for(record.id) is None

        box.fill(token)
        time.sleep(0.3)
        click(page, "Continue")
        session = wait_for(lambda: app.client_for(record.id), 30, "the code to attach").session
        page.get_by_role("button", name="I agree").wait_for()
        assert record.id in modal_text(page)  # the consent names it
        drive_to(session, "break", page=False)
        page.locator(".mantine-Modal-content").last.wait_for()
        # ... and the panel beside the game shows it all along.
        hud = page.get_by_text(f"Participant ID: {record.id}")
        wait_for(lambda: hud.count() >= 1, 10, "the ID in the HUD")


# ---------------------------------------------------------------- the play area


def world_rect(page) -> dict:
    """The world (0..W, 0..H m) on the page, in CSS pixels, from the page's own camera."""
    cam = page.evaluate(
        "() => { const c = window.__viserMutable.camera;"
        " const r = window.__viserMutable.canvas.getBoundingClientRect();"
        " return {fov: c.fov, x: r.x, y: r.y, w: r.width, h: r.height}; }"
    )
    half_h = CAMERA_Z * math.tan(math.radians(cam["fov"]) / 2)
    ppm = cam["h"] / (2 * half_h)
    cx, cy = cam["x"] + cam["w"] / 2, cam["y"] + cam["h"] / 2
    return {
        "left": cx - (W / 2) * ppm,
        "right": cx + (W / 2) * ppm,
        "top": cy - (H / 2) * ppm,
        "bottom": cy + (H / 2) * ppm,
        "ppm": ppm,
        "view_top_m": CENTER[1] + half_h,
        "cy": cy,
    }


COVER_JS = """(pts) => pts.filter(([x, y]) => {
  const e = document.elementFromPoint(x, y);
  return e !== window.__viserMutable.canvas;
}).map(([x, y]) => { const e = document.elementFromPoint(x, y);
  return [x, y, e ? e.tagName + "." + String(e.className).slice(0, 60) : null]; })"""


@pytest.mark.parametrize("size", [(1280, 800), (800, 600)])
def test_nothing_covers_the_play_area_and_the_tab_has_the_study_title(
    size, protocol, new_page, tmp_path
):
    # Up held from the start keeps the lander flying: one left alone crashed 1.6 s in, and on a
    # loaded CI machine the check then met the next break page's overlay fading in.
    longer = longer_practice(protocol, max_steps=3000)
    data = tmp_path / "participants"
    _, token = ParticipantStore(data).create(longer)
    page = new_page(*size)
    with running_app(longer, data) as app:
        client = open_session(page, app, token)
        session = client.session
        drive_to(session, "break", page=False)
        wait_for(lambda: session.view().can_start, 60, "the first episode")
        time.sleep(1.5)  # the page's own notices (software GL) have shown up by now
        page.keyboard.down("ArrowUp")
        wait_for(lambda: session.view().phase == "playing", 10, "the episode")
        for part in ("content", "overlay"):  # the break page's dialog fading out
            page.locator(f".mantine-Modal-{part}").last.wait_for(state="detached", timeout=10_000)
        r = world_rect(page)
        assert r["right"] - r["left"] > 0.5 * size[0] or r["bottom"] - r["top"] > 0.5 * size[1]
        pts = [
            (
                r["left"] + 2 + (r["right"] - r["left"] - 4) * i / 15,
                r["top"] + 2 + (r["bottom"] - r["top"] - 4) * j / 9,
            )
            for i in range(16)
            for j in range(10)
        ]
        covered = page.evaluate(COVER_JS, pts)
        assert session.view().phase == "playing", "the episode ended before the check"
        page.keyboard.up("ArrowUp")
        assert not covered, f"{len(covered)} points of the play area covered, e.g. {covered[:3]}"
        assert page.title() == longer.page_title


def _marker_pixels(png: bytes, r: dict, x_m: float) -> tuple[int, int]:
    """(marker-coloured, light label) pixels in the top strip of the view around ``x_m``."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    top = int(r["cy"] - (r["view_top_m"] - CENTER[1]) * r["ppm"])
    x = int(r["left"] + x_m * r["ppm"])
    strip = img[max(top, 0) : top + 90, max(x - 60, 0) : x + 60]
    near = np.abs(strip - np.array(MARKER_RGB)).sum(axis=2) < 60
    light = strip.min(axis=2) > 200
    return int(near.sum()), int(light.sum())


def test_a_lander_above_the_view_has_an_edge_marker_with_its_height(protocol, new_page, tmp_path):
    longer = longer_practice(protocol, max_steps=3000)
    data = tmp_path / "participants"
    _, token = ParticipantStore(data).create(longer)
    page = new_page(1280, 800)
    with running_app(longer, data) as app:
        client = open_session(page, app, token)
        session = client.session
        frames = []
        session.add_listener(lambda k, p: frames.append(p) if k == "frame" else None)
        drive_to(session, "break", page=False)
        wait_for(lambda: session.view().can_start, 60, "the first episode")
        time.sleep(1.5)
        r = world_rect(page)
        page.keyboard.down("ArrowUp")  # starts the episode and climbs
        wait_for(
            lambda: frames and frames[-1].step > 0 and frames[-1].lander[1] > r["view_top_m"] + 3,
            30,
            "the lander to climb out of the top of the view",
        )
        # A starved software-GL page draws the server's frames late: the marker is looked for in
        # screenshots until it shows, the lander climbing on above the view all the while.
        deadline = time.monotonic() + 20
        while True:
            assert session.view().phase == "playing", "the episode ended before the marker showed"
            x_m = min(max(frames[-1].lander[0], 0.5), W - 0.5)
            marker, label = _marker_pixels(page.screenshot(), r, x_m)
            if (marker > 30 and label > 30) or time.monotonic() > deadline:
                break
        page.keyboard.up("ArrowUp")
        assert marker > 30, f"no marker at the top edge ({marker} marker-coloured pixels)"
        assert label > 30, f"no height label beside it ({label} light pixels)"


# ---------------------------------------------------------------- breaks


def test_a_block_change_says_which_block_the_last_result_was_and_what_is_left(
    protocol, new_page, tmp_path
):
    data = tmp_path / "participants"
    _, token = ParticipantStore(data).create(protocol)
    page = new_page(1280, 800)
    with running_app(protocol, data) as app:
        session = open_session(page, app, token).session
        n_practice = protocol.practice.episodes
        total = n_practice + 2 * protocol.condition_block.episodes
        drive_to(session, "break", page=False)
        text = modal_text(page)
        assert f"1 of {total}" in text and "minute" in text, text
        while len(session.outcomes()) < n_practice:
            drive_to(session, "playing", page=False)
            wait_for(lambda: session.view().phase != "playing", 60, "the episode to end")
        wait_for(lambda: session.view().block_index == 1, 20, "block 1")
        page.get_by_text("Block 1 of 2").first.wait_for(timeout=20_000)
        text = modal_text(page)
        last = session.outcomes()[-1][2]
        from study_server.web.pages import outcome_text

        # The result is the practice's, and the page says so.
        assert "Practice" in text and outcome_text(last) in text, text
        assert f"{n_practice + 1} of {total}" in text and "minute" in text, text


# ---------------------------------------------------------------- screenshots


def flying(frames) -> float:
    """The lander's height in the last frame of an episode in flight (0 before one)."""
    return frames[-1].lander[1] if frames and frames[-1].step > 0 else 0.0


def test_screenshots_of_each_step(protocol, new_page, tmp_path, screenshot):
    """What a participant sees at each step, written to docs/screenshots/ when
    STUDY_SCREENSHOTS=1 (regenerate them with `make screenshots`)."""
    longer = longer_practice(protocol, max_steps=400)
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(longer)
    page = new_page(1280, 800)

    def shot(name: str, settle_s: float = 0.6) -> None:
        screenshot(page, name, settle_s)

    with running_app(longer, data) as app:
        client = open_session(page, app, token)
        session = client.session
        page.get_by_role("button", name="I agree").wait_for(timeout=30_000)
        shot("01_consent")
        click(page, "I agree")
        page.get_by_role("button", name="Start practice").wait_for()
        shot("02_instructions")
        click(page, "Start practice")
        wait_for(lambda: session.view().can_start, 60, "the first episode")
        shot("03_practice_break")
        frames = []
        session.add_listener(lambda k, p: frames.append(p) if k == "frame" else None)
        # Practice episode 1: Up held from its start climbs straight out of the top of the view.
        top = world_rect(page)["view_top_m"]
        page.keyboard.down("ArrowUp")
        wait_for(lambda: flying(frames) > top + 4, 30, "the climb")
        shot("05_above_the_view")
        page.keyboard.up("ArrowUp")
        # Practice episode 2: in flight, the main engine on.
        wait_for(lambda: len(session.outcomes()) == 1 and session.view().can_start, 60, "ep 2")
        page.keyboard.press("Space")
        wait_for(lambda: flying(frames) > 0 and frames[-1].step > 15, 30, "the flight")
        page.keyboard.down("ArrowUp")
        shot("04_playing", settle_s=0.15)
        page.keyboard.up("ArrowUp")
        while session.view().block_index != 1 or session.view().phase != "break":
            if session.view().phase == "break" and session.view().can_start:
                page.keyboard.press("Space")
            time.sleep(0.05)
        wait_for(lambda: session.view().can_start, 60, "block 1")
        page.get_by_text("Block 1 of 2").first.wait_for()
        shot("06_block_change")
        while session.view().phase != "survey":
            if session.view().phase == "break" and session.view().can_start:
                page.keyboard.press("Space")
            time.sleep(0.05)
        page.get_by_text("Questionnaire").first.wait_for(timeout=30_000)
        items = session.view().survey
        chosen = {it.id: 1 + (3 * n) % 7 for n, it in enumerate(items[:5])}
        for n, it in enumerate(items[:5]):
            answer(page, n, chosen[it.id])
        wait_for(lambda: highlighted(page, items) == chosen, 10, "the answers highlighted")
        shot("07_survey")
        for n in range(5, len(items)):
            answer(page, n, 4)
        wait_for(lambda: len(highlighted(page, items)) == len(items), 10, "every answer")
        click(page, "Submit answers")
        page.get_by_text("Your participant ID is").first.wait_for(timeout=20_000)
        assert session.view().phase == "done"  # the debrief is the end: nothing more to click
        shot("08_debrief")
