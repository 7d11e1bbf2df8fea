"""The device check measures what play needs, in a real browser (headless Debian Chromium,
playwright) against the real in-process server: round trips once the page has settled (after
the key press), so a page on this machine passes the README's ``max_rtt_p95_ms = 150`` while a
page slowed on purpose is asked again and then screened out; frames counted while the game's
scene moves; a window too small asked to be enlarged and checked again; "I have no keyboard"
asking for confirmation. Every verdict names its reason on the page and in its event.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import pytest
from helpers import REPO, SMOKE, click, machine_busy, running_app, wait_for

from study_server.server.device import MEASURE_S, SLOW_TRIES, verdict
from study_server.server.game_loop import HZ
from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_events
from study_server.server.storage import ParticipantStore

# The README's round trip and viewport. No bar on frames: a software-rendered page on a loaded
# 2-core test machine draws a few frames a second (1.5 to 25 measured with the scene moving).
README_DEVICE = "\n[device]\nmin_fps = 0\nmax_rtt_p95_ms = 150\nmin_viewport = [1024, 640]\n"
ANY_RTT = README_DEVICE.replace("150", "60000")  # the checks of a page's window or keyboard only
# Blocks the page's main thread 400 ms in every 500: what a machine far too slow does.
SLOW_PAGE = """
setInterval(function () {
  const t = performance.now();
  while (performance.now() - t < 400) {}
}, 500);
"""


def protocol_with(tmp_path: Path, extra: str):
    folder = tmp_path / "protocols"
    folder.mkdir(exist_ok=True)
    path = folder / "device.toml"
    path.write_text(SMOKE.read_text(encoding="utf-8") + extra, encoding="utf-8")
    return load_protocol(path, root=REPO)


@contextlib.contextmanager
def at_the_check(page, tmp_path: Path, device: str = README_DEVICE):
    """P001's link opened in ``page`` on a running app whose protocol has ``device``; yields
    (store, app) with the page on the device check."""
    protocol = protocol_with(tmp_path, device)
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    _, token = store.create(protocol)
    with running_app(protocol, data) as app:
        page.goto(app.url(token))
        yield store, app


def modal_text(page) -> str:
    page.locator(".mantine-Modal-content").last.wait_for(timeout=60_000)
    return page.locator(".mantine-Modal-content").last.inner_text()


def checks(store, pid: str = "P001") -> list[dict]:
    return [e for e in read_events(store.dir(pid)) if e["type"] == "device_check"]


def press_when_asked(page, key: str = "Space") -> None:
    page.get_by_text("press any key").first.wait_for(timeout=90_000)
    time.sleep(0.5)
    page.keyboard.press(key)


def test_only_what_cannot_change_is_final():
    assert verdict(["keyboard"], 0) and verdict(["viewport", "keyboard"], 0)
    assert not verdict(["viewport"], 0) and not verdict(["viewport"], 5)
    assert not verdict(["fps"], 1) and not verdict(["rtt", "viewport"], SLOW_TRIES - 1)
    assert verdict(["rtt"], SLOW_TRIES) and verdict(["fps", "viewport"], SLOW_TRIES)


@pytest.mark.browser
@pytest.mark.quiet
def test_a_settled_page_passes_the_readme_round_trip_while_drawing_the_scene(page, tmp_path):
    """Before: the pings ran while the page loaded (p95 597 ms at 1280 x 800: screened out).
    A machine this starved answers a still page's pings in 0.2 to 2.5 s (measured at load 17
    on 2 cores, page drawing 1.5 frames/s): no study could run on it, so no verdict here."""
    assert "max_rtt_p95_ms = 150" in (REPO / "README.md").read_text(encoding="utf-8")
    # Marked quiet: make test runs it after the parallel phase, alone. The cores can still be
    # busy as it begins (69% at one reading in a clean-clone run, and it skipped): wait for them
    # to settle, for up to a minute.
    deadline = time.monotonic() + 60
    while (busy := machine_busy()) > 0.5 and time.monotonic() < deadline:
        pass
    if busy > 0.5:
        pytest.skip(f"{100 * busy:.0f}% of the cores busy for 60 s: round trips not this page's")
    with at_the_check(page, tmp_path) as (store, app):
        press_when_asked(page)
        client = wait_for(lambda: app.client_for("P001"), 30, "the page to attach")
        # A loaded machine may be slow once: the page says so and asks again, as it would ask
        # a participant.
        deadline = time.monotonic() + 120
        while store.status("P001") == "device_check":
            assert time.monotonic() < deadline, checks(store)
            if len(checks(store)) == 1 and "check again" in modal_text(page):
                press_when_asked(page)
                break
            time.sleep(0.2)
        page.get_by_role("button", name="I agree").wait_for(timeout=90_000)
        # Frames were counted while the server moved the lander at the game's rate.
        assert client.renderer.frames_drawn >= 0.9 * MEASURE_S * HZ
    check = checks(store)[-1]
    assert check["passed"] and check["final"] and check["failed"] == [], check
    assert check["pings"] >= 15 and check["rtt_p95_ms"] <= 150, check
    assert check["viewport"] == [1280, 720] and check["frames"] > 0


@pytest.mark.browser
def test_a_page_slowed_on_purpose_is_asked_again_then_screened_out_naming_why(page, tmp_path):
    with at_the_check(page, tmp_path) as (store, _):
        press_when_asked(page)  # the page settled, then slowed: the check's time only
        page.evaluate(SLOW_PAGE)
        page.get_by_text("check again").first.wait_for(timeout=90_000)
        text = modal_text(page)
        assert "connection answered too slowly" in text and "1 more check" in text, text
        assert store.status("P001") == "device_check"
        press_when_asked(page)
        page.get_by_text("cannot go on on this device").first.wait_for(timeout=90_000)
        assert "the connection answers too slowly" in modal_text(page)
        wait_for(lambda: store.status("P001") == "screened_out", 20, "screened out recorded")
    first, second = checks(store)
    assert not first["passed"] and not first["final"] and "rtt" in first["failed"], first
    assert first["rtt_p95_ms"] > 150 and "round trip p95" in " ".join(first["reasons"])
    assert not second["passed"] and second["final"] and "rtt" in second["failed"], second
    events = read_events(store.dir("P001"))
    assert [e["phase"] for e in events if e["type"] == "phase"] == ["device_check", "screened_out"]


@pytest.mark.browser
def test_a_small_window_is_asked_to_enlarge_and_checked_again(new_page, tmp_path):
    """Before: a final screen-out at one key press."""
    page = new_page(900, 600)
    with at_the_check(page, tmp_path, ANY_RTT) as (store, _):
        press_when_asked(page)
        page.get_by_text("window is too small").first.wait_for(timeout=90_000)
        text = modal_text(page)
        assert "900 x 600" in text and "1024 x 640" in text and "check again" in text, text
        assert store.status("P001") == "device_check"
        page.set_viewport_size({"width": 1280, "height": 800})
        press_when_asked(page)
        page.get_by_role("button", name="I agree").wait_for(timeout=90_000)
    first, second = checks(store)
    assert first["failed"] == ["viewport"] and not first["final"], first
    assert first["reasons"] == ["viewport 900x600, smaller than 1024x640"]
    assert second["passed"] and second["viewport"] == [1280, 800], second


@pytest.mark.browser
def test_no_keyboard_is_secondary_and_asks_for_confirmation(page, tmp_path):
    with at_the_check(page, tmp_path, ANY_RTT) as (store, _):
        page.get_by_text("press any key").first.wait_for(timeout=90_000)
        click(page, "I have no keyboard")
        page.get_by_text("Are you sure you have none?").first.wait_for(timeout=30_000)
        assert store.status("P001") == "device_check" and checks(store) == []
        click(page, "Back: I have a keyboard")
        click(page, "I have no keyboard")
        click(page, "Yes, I have no keyboard")
        page.get_by_text("cannot go on on this device").first.wait_for(timeout=90_000)
        assert "it needs a physical keyboard" in modal_text(page)
        wait_for(lambda: store.status("P001") == "screened_out", 20, "screened out recorded")
    (check,) = checks(store)
    assert check["failed"] == ["keyboard"] and check["final"] and not check["keyboard"], check


@pytest.mark.browser
def test_enter_starts_the_check_and_never_presses_the_focused_button(page, tmp_path):
    with at_the_check(page, tmp_path, ANY_RTT) as (store, _):
        page.get_by_text("press any key").first.wait_for(timeout=90_000)
        page.get_by_role("button", name="I have no keyboard").focus()
        time.sleep(0.5)
        page.keyboard.press("Enter")
        page.get_by_role("button", name="I agree").wait_for(timeout=90_000)
    (check,) = checks(store)
    assert check["passed"] and check["key"] == "Enter", check
