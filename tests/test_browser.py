"""The whole study through a real browser: headless Debian Chromium against the real server.

Real everything: ``StudyApp`` (viser) on a free loopback port, the real ``SessionRegistry`` and
``Session`` (game loop, recorder, copilots) on ``protocols/smoke.toml``, a participant made by
``ParticipantStore``, and keys typed by playwright into the page (through ``keys.js``).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import pytest
from helpers import REPO, answer_group, click, open_session, running_app, wait_for

from study_server.server.recorder import read_events
from study_server.server.storage import ParticipantStore, SessionLock

pytestmark = pytest.mark.browser

ARTIFACTS = REPO / "tests" / "artifacts"


class FrameLog:
    """Every Frame the session emits, as the renderer receives them."""

    def __init__(self, session):
        self.frames = []
        self.unsubscribe = session.add_listener(
            lambda kind, payload: self.frames.append(payload) if kind == "frame" else None
        )

    def of(self, episode_key):
        return [f for f in self.frames if f.episode_key == episode_key and f.step > 0]


def play_episode(page, session, keys_down=(), hold_s=0.0, taps=()):
    """Start the next episode with Space, type ``keys_down`` / ``taps``, wait for its end."""
    wait_for(lambda: session.view().can_start, 60, "the next episode to be ready")
    played = len(session.outcomes())
    page.keyboard.press("Space")
    wait_for(lambda: session.view().phase == "playing", 10, "the episode to start")
    for k in keys_down:
        page.keyboard.down(k)
    time.sleep(hold_s)
    for k in taps:
        page.keyboard.down(k)
        time.sleep(0.1)
        page.keyboard.up(k)
    for k in keys_down:
        page.keyboard.up(k)
    wait_for(lambda: len(session.outcomes()) > played, 60, "the episode to end")


def test_full_session_through_the_browser(protocol, page, tmp_path):
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    record, token = store.create(protocol)
    with running_app(protocol, data) as app:
        client = open_session(page, app, token)
        session = client.session
        assert session.participant_id == record.id
        log = FrameLog(session)
        click(page, "I agree")
        wait_for(lambda: session.view().phase == "instructions", what="instructions")
        click(page, "Start practice")

        # Practice 1, started by pressing Up (an arrow key starts an episode, too) and holding
        # it to the end: the lander climbs.
        wait_for(lambda: session.view().can_start, 60, "practice episode 1 to be ready")
        key1 = session.terrain().episode_key
        page.keyboard.down("ArrowUp")
        wait_for(lambda: len(session.outcomes()) >= 1, 60, "practice episode 1 to end")
        page.keyboard.up("ArrowUp")
        up = log.of(key1)
        assert up and all(f.keys == 1 and f.main_on for f in up), "Up was not held throughout"
        assert up[-1].lander[1] > up[0].lander[1] + 0.5, "Up held, yet the lander did not rise"

        # A reload in the break finds the same participant where they were.
        before = session.view()
        page.reload()
        client2 = wait_for(
            lambda: (c := app.client_for(record.id)) is not client and c, 60, "the reloaded page"
        )
        assert client2.session is session
        hud = f"Episode {before.episode} of {before.episodes_in_block}"
        page.get_by_text(hud).first.wait_for()
        assert session.view().phase == "break"

        # Practice 2: no key -> the lander falls.
        wait_for(lambda: session.view().can_start, 60, "practice episode 2 to be ready")
        key2 = session.terrain().episode_key
        play_episode(page, session)
        idle = log.of(key2)
        assert idle and all(f.keys == 0 for f in idle)
        assert idle[-1].lander[1] < idle[0].lander[1] - 0.5, "no key, yet the lander did not fall"

        # The copilot blocks, with scripted keys.
        while (phase := session.view().phase) != "survey":
            if phase == "playing":  # a late tap (the page lags under software GL) started one
                wait_for(lambda: session.view().phase != "playing", 60, "the episode to end")
            else:
                play_episode(page, session, taps=("ArrowLeft", "ArrowRight", "ArrowUp"))

        # The survey: every item is required.
        assert session.view().phase == "survey"
        items = session.view().survey
        page.get_by_text("Questionnaire").wait_for()
        answers = {it.id: 1 + (n % 7) for n, it in enumerate(items)}
        for n, it in enumerate(items[:-1]):
            answer_group(page, n, answers[it.id])
        click(page, "Submit answers")
        page.get_by_text(f"Still unanswered: {len(items)} (").wait_for()
        assert session.view().phase == "survey"
        answer_group(page, len(items) - 1, answers[items[-1].id])
        time.sleep(0.3)
        click(page, "Submit answers")
        wait_for(lambda: session.view().phase == "done", 20, "the end")
        page.get_by_text("Thank you").first.wait_for()

    # The data on disk.
    pdir = store.dir(record.id)
    ends = [e for e in read_events(pdir) if e["type"] == "episode_end"]
    expected = protocol.practice.episodes + len(record.order) * protocol.condition_block.episodes
    assert len(ends) == expected
    assert [e["block"] for e in ends] == sorted(e["block"] for e in ends)
    assert {e["block"] for e in ends} == {0, 1, 2}
    survey = json.loads((pdir / "survey.json").read_text())
    assert survey["answers"] == answers


def test_game_screenshot(protocol, page, tmp_path):
    """tests/artifacts/game.png: the game mid-flight (terrain, flags, lander, legs, flames, HUD).

    Smoke episodes last 1.2 s and a screenshot of a software-rendered page takes about 1 s, so
    this participant's practice episodes are longer (a copy of the protocol with only that
    changed; the copy keeps the file's sha256, which is fine for a picture).
    """
    longer = dataclasses.replace(
        protocol, practice=dataclasses.replace(protocol.practice, max_steps=500)
    )
    data = tmp_path / "participants"
    _, token = ParticipantStore(data).create(longer)
    with running_app(longer, data) as app:
        client = open_session(page, app, token)
        session = client.session
        click(page, "I agree")
        wait_for(lambda: session.view().phase == "instructions", what="instructions")
        click(page, "Start practice")
        wait_for(lambda: session.view().can_start, 60, "the first episode to be ready")
        _dismiss_notifications(page)
        log = FrameLog(session)
        page.keyboard.press("Space")
        # Let it fall into the upper middle of the screen, then brake with the main engine.
        wait_for(lambda: log.frames and log.frames[-1].lander[1] < 12.0, 30, "the lander to fall")
        page.keyboard.down("ArrowUp")
        wait_for(lambda: log.frames[-1].main_on, 10, "the main engine")
        time.sleep(0.1)
        page.screenshot(path=str(_artifact("game.png")))
        page.keyboard.up("ArrowUp")
        assert client.renderer.frames_drawn > 10


def test_unknown_and_missing_token(protocol, page, tmp_path):
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    record, token = store.create(protocol)
    with running_app(protocol, data) as app:
        page.goto(app.url("not-a-real-token"))
        page.get_by_text("This link is not recognised.").wait_for(timeout=60_000)
        assert app.client_for(record.id) is None
        assert app.registry.live() == []  # an unknown link builds no session

        page.goto(app.url())
        page.get_by_text("This page needs the personal link").wait_for(timeout=60_000)
        box = page.get_by_role("textbox").first
        box.fill("wrong code")
        time.sleep(0.3)
        click(page, "Continue")
        page.get_by_text("This code is not recognised.").wait_for()

        box.fill(token)
        time.sleep(0.3)
        click(page, "Continue")
        client = wait_for(lambda: app.client_for(record.id), 30, "the typed code to attach")
        page.get_by_role("button", name="I agree").wait_for()
        # The code went into the URL: a reload resumes without typing it again.
        # The page runs the server's script asynchronously to drawing the GUI: wait, don't race.
        page.wait_for_url(f"**/?p={token}", timeout=10_000)
        page.reload()
        wait_for(lambda: (c := app.client_for(record.id)) is not client and c, 60, "reload")
        page.get_by_role("button", name="I agree").wait_for()


def test_withdrawn_link_shows_the_end_and_records_nothing(protocol, page, tmp_path):
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    record, token = store.create(protocol)
    store.withdraw(record.id, reason="test")
    before = (store.dir(record.id) / "events.jsonl").read_bytes()
    with running_app(protocol, data) as app:
        page.goto(app.url(token))
        page.get_by_text("This session has ended.").wait_for(timeout=60_000)
        assert app.registry.live() == [] and app.client_for(record.id) is None
    assert (store.dir(record.id) / "events.jsonl").read_bytes() == before


def test_participant_held_by_another_server_is_refused_then_resumes(protocol, page, tmp_path):
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    record, token = store.create(protocol)
    other_server = SessionLock(store.dir(record.id))
    before = (store.dir(record.id) / "events.jsonl").read_bytes()
    with running_app(protocol, data) as app:
        try:
            page.goto(app.url(token))
            page.get_by_text("cannot be opened right now").wait_for(timeout=60_000)
            assert app.registry.live() == []
            assert (store.dir(record.id) / "events.jsonl").read_bytes() == before
        finally:
            other_server.release()
        page.reload()
        page.get_by_role("button", name="I agree").wait_for(timeout=60_000)


def test_second_window_takes_over(protocol, browser, tmp_path):
    data = tmp_path / "participants"
    _, token = ParticipantStore(data).create(protocol)
    with running_app(protocol, data) as app:
        first = browser.new_page()
        second = browser.new_page()
        try:
            c1 = open_session(first, app, token)
            session = c1.session
            pid = session.participant_id
            second.goto(app.url(token))
            c2 = wait_for(lambda: (c := app.client_for(pid)) is not c1 and c, 60, "window 2")
            assert c2.session is session  # one participant, one live session
            first.get_by_text("Opened in another window").wait_for(timeout=30_000)
            assert c1.session is None
        finally:
            first.close()
            second.close()


def _dismiss_notifications(page) -> None:
    """Close viser's "software WebGL" notice so the screenshot shows the game only."""
    for button in page.locator(".mantine-Notification-closeButton").all():
        button.click()


def _artifact(name: str) -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS / name
