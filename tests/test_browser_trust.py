"""Data one can trust from a real browser: episodes the participant did not fly are aborted and
replayed, a break counts only once its page is on screen, an idle session ends as abandoned,
and every episode records what the page measured.

Real everything, as in ``test_browser.py``: headless Debian Chromium (playwright) against the
real ``StudyApp`` on ``protocols/smoke.toml`` (a copy with shorter or longer blocks where a test
needs it; the copy keeps the file's sha256, which is fine here: nothing is analysed across
protocols). Hiding a tab is emulated the way the page would see it (``document.hidden`` and a
``visibilitychange`` event: headless Chromium never hides a page); losing focus is real (a
second page brought to the front, with focus emulation off).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time

import pytest
from helpers import click, open_session, running_app, wait_for

from study_server.evaluation.load import episodes_from_events
from study_server.experimenter.commands import export_rows
from study_server.server.recorder import read_events
from study_server.server.recruitment import RecruitmentSpec
from study_server.server.session import ABANDONED_TEXT, TIMED_OUT_TEXT
from study_server.server.storage import ParticipantStore, SessionLock, participant_status

pytestmark = pytest.mark.browser

HIDE = """() => {
  Object.defineProperty(document, "hidden", { value: true, configurable: true });
  Object.defineProperty(document, "visibilityState", { value: "hidden", configurable: true });
  document.dispatchEvent(new Event("visibilitychange"));
}"""
SHOW = """() => {
  delete document.hidden;
  delete document.visibilityState;
  document.dispatchEvent(new Event("visibilitychange"));
}"""
# The page clock (ms since the epoch) at which the break page of each episode first showed in
# a dialog: "<episode> <who>" -> ms. Same machine, same clock as the server's event times.
WATCH_BREAKS = """
window.__breaks = {};
new MutationObserver(() => {
  for (const el of document.querySelectorAll('[role="dialog"]')) {
    const m = /Next: episode (\\d+) of \\d+, (on your own|with copilot \\w)/.exec(el.textContent);
    if (m && !(m[1] + " " + m[2] in window.__breaks))
      window.__breaks[m[1] + " " + m[2]] = performance.timeOrigin + performance.now();
  }
}).observe(document, { subtree: true, childList: true, characterData: true });
"""


def shaped(protocol, practice=None, block=None, **fields):
    """The smoke protocol with (episodes, max_steps) of practice / copilot blocks replaced."""
    if practice is not None:
        fields["practice"] = dataclasses.replace(protocol.practice, **practice)
    if block is not None:
        fields["condition_block"] = dataclasses.replace(protocol.condition_block, **block)
    return dataclasses.replace(protocol, **fields)


def events_of(pdir, kind):
    return [e for e in read_events(pdir) if e["type"] == kind]


def to_break(page, app, token):
    """Consent and instructions: returns (client, session) at the first break."""
    client = open_session(page, app, token)
    session = client.session
    click(page, "I agree")
    wait_for(lambda: session.view().phase == "instructions", what="instructions")
    click(page, "Start practice")
    wait_for(lambda: session.view().phase == "break", what="the first break")
    return client, session


def start(page, session, timeout=60, hold=None):
    """Space once the break can start (or ``hold``, an arrow key pressed and held: it starts
    the episode too, and acts from its first step); waits for the episode to play."""
    wait_for(lambda: session.view().can_start, timeout, "the episode to be startable")
    if hold is None:
        page.keyboard.press("Space")
    else:
        page.keyboard.down(hold)
    wait_for(lambda: session.view().phase == "playing", 20, "the episode to start")


def finish(session, n, timeout=60):
    wait_for(lambda: len(session.outcomes()) >= n, timeout, f"{n} finished episodes")
    wait_for(lambda: session.view().phase != "playing", timeout, "the break")


@contextlib.contextmanager
def flying(session, steps=10):
    """Yields a wait until the episode started inside the block has flown ``steps`` steps. Its
    frames are watched from before it starts: on a loaded machine the test's thread came back
    after a lander's short flight had ended, and waited in vain (seen with 5 test processes)."""
    seen = []
    unsubscribe = session.add_listener(
        lambda kind, f: kind == "frame" and f.step >= steps and seen.append(f)
    )
    try:
        yield lambda: wait_for(lambda: seen, 20, f"{steps} steps of play")
    finally:
        unsubscribe()


def assert_replayed(pdir, session, key, reason):
    """``key`` was aborted for ``reason`` and is in no outcome, export row or analysis episode;
    its steps are kept aside; the next attempt has the same seed."""
    aborted = [e for e in events_of(pdir, "episode_aborted") if e["episode_key"] == key]
    assert len(aborted) == 1, aborted
    a = aborted[0]
    assert a["reason"] == reason and a["steps"] > 0
    assert not any(e["episode_key"] == key for e in events_of(pdir, "episode_end"))
    assert not any(r["episode_key"] == key for r in export_rows(pdir.parent))
    record = ParticipantStore(pdir.parent).load(pdir.name)
    analysed = episodes_from_events(pdir.name, read_events(pdir), record)
    assert not any(e.key == key for e in analysed)
    assert len(session.outcomes()) == len(analysed)  # the aborted attempt counts nowhere
    kept = (pdir / "rrd" / f"{key}.aborted.jsonl").read_text().splitlines()
    assert len(kept) == a["steps"]  # its partial steps stay for audit
    assert not (pdir / "transitions" / f"{key}.npz").exists()
    again = key[:-1] + str(int(key[-1]) + 1)
    starts = {e["episode_key"]: e for e in events_of(pdir, "episode_start")}
    assert starts[again]["seed"] == starts[key]["seed"]
    return a


def test_tab_closed_mid_episode_is_aborted_and_replayed(protocol, browser, tmp_path):
    """The tab is closed 0.7 s into a copilot episode: the episode stops at once, is recorded
    as aborted, never reaches the copilot's fine-tune data, and is flown again on return."""
    proto = shaped(protocol, practice={"episodes": 1}, block={"max_steps": 150})
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(proto)
    pdir = data / record.id
    cond = record.order[0]
    with running_app(proto, data) as app:
        first = browser.new_page()
        _, session = to_break(first, app, token)
        start(first, session)
        finish(session, 1)
        start(first, session)  # block 1 episode 1: the first copilot
        time.sleep(0.7)
        first.close()
        wait_for(lambda: events_of(pdir, "episode_aborted"), 10, "the abort")
        a = events_of(pdir, "episode_aborted")[0]
        assert a["episode_key"] == "b1e01a1" and a["reason"] == "detached"
        assert 0 < a["steps"] < 150  # stopped when the page went, not flown to the end
        # The event is written just before the session moves to the break (ci under load
        # once read the phase in between).
        wait_for(lambda: session.view().phase == "break", 10, "the break after the abort")

        page = browser.new_page()
        try:
            client = open_session(page, app, token)
            page.get_by_text("Your last episode was interrupted").wait_for(timeout=30_000)
            assert client.session is session
            start(page, session)
            finish(session, 2)
        finally:
            page.close()
        wait_for(lambda: events_of(pdir, "finetune"), 30, "the fine-tune of the replay")
    assert_replayed(pdir, session, "b1e01a1", "detached")
    # Only the replay reached the copilot: one fine-tune, on it, with its steps in the buffer.
    (ft,) = events_of(pdir, "finetune")
    (end,) = [e for e in events_of(pdir, "episode_end") if e["block"] == 1]
    assert ft["condition"] == cond and ft["episode_key"] == end["episode_key"] == "b1e01a2"
    assert ft["buffer"] == end["steps"]
    # What the page measured during the replay.
    assert end["fps"] > 0 and end["rtt_samples"] > 0 and end["rtt_p95_ms"] >= end["rtt_median_ms"]
    assert end["hidden_ms"] == 0 and end["disconnects"] == 0


def test_hidden_tab_mid_episode_is_aborted_and_replayed(protocol, page, tmp_path):
    proto = shaped(protocol, practice={"max_steps": 150})
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(proto)
    pdir = data / record.id
    with running_app(proto, data) as app:
        _, session = to_break(page, app, token)
        with flying(session) as flown:
            start(page, session)
            flown()
        page.evaluate(HIDE)
        wait_for(lambda: events_of(pdir, "episode_aborted"), 10, "the abort")
        # Hidden, the page does not confirm the break, so nothing can start.
        time.sleep(0.5)
        assert not session.view().break_shown and not session.view().can_start
        page.evaluate(SHOW)
        page.get_by_text("the page was hidden").wait_for(timeout=30_000)
        start(page, session)
        finish(session, 1)
    a = assert_replayed(pdir, session, "b0e01a1", "hidden")
    assert a["steps"] < 150
    end = events_of(pdir, "episode_end")[0]
    assert end["episode_key"] == "b0e01a2" and end["hidden_ms"] == 0


def test_window_losing_focus_mid_episode_is_aborted(protocol, page, tmp_path):
    proto = shaped(protocol, practice={"max_steps": 150})
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(proto)
    pdir = data / record.id
    with running_app(proto, data) as app:
        _, session = to_break(page, app, token)
        # Off after the page loaded (playwright turns it on again for each new document).
        cdp = page.context.new_cdp_session(page)
        cdp.send("Emulation.setFocusEmulationEnabled", {"enabled": False})
        with flying(session) as flown:
            start(page, session)
            flown()
        other = page.context.new_page()
        other.bring_to_front()  # another window comes to the front: a real blur
        wait_for(lambda: events_of(pdir, "episode_aborted"), 10, "the abort")
        page.bring_to_front()
        page.get_by_text("another window came to the front").wait_for(timeout=30_000)
        start(page, session)
        finish(session, 1)
    assert_replayed(pdir, session, "b0e01a1", "blurred")


def test_reload_and_takeover_mid_episode_are_aborted(protocol, browser, tmp_path):
    # Long episodes: on a loaded CI machine the takeover came more than 500 steps (10 s) after
    # the second episode began, which had timed out by then, and there was nothing to abort.
    proto = shaped(protocol, practice={"max_steps": 3000})
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(proto)
    pdir = data / record.id
    first, second = browser.new_page(), browser.new_page()
    try:
        with running_app(proto, data) as app:
            client, session = to_break(first, app, token)
            with flying(session) as flown:
                start(first, session, hold="ArrowUp")  # as below: the flight outlasts a reload
                flown()
            first.reload()
            wait_for(lambda: events_of(pdir, "episode_aborted"), 10, "the abort on reload")
            first.keyboard.up("ArrowUp")  # else the next down is a repeat, which starts nothing
            wait_for(lambda: app.client_for(record.id) not in (None, client), 60, "reload")
            # Another tab, loaded beforehand (a page load outlasts a falling lander); the
            # participant's code typed there mid-episode takes the participant over.
            second.goto(app.url())
            second.get_by_text("This page needs the personal link").wait_for(timeout=60_000)
            box = second.get_by_role("textbox").first
            box.fill(token)
            with flying(session) as flown:
                # Up held from the first step: a lander left alone crashed 1.6 s after its start,
                # before the takeover (2.6 s after it on one CI run), and then there was no
                # episode to abort; Up pressed after the start came too late under load.
                start(first, session, hold="ArrowUp")
                flown()
            click(second, "Continue")
            first.get_by_text("Opened in another window").wait_for(timeout=30_000)
            wait_for(lambda: len(events_of(pdir, "episode_aborted")) > 1, 10, "the takeover abort")
    finally:
        first.close()
        second.close()
    reasons = [(e["episode_key"], e["reason"]) for e in events_of(pdir, "episode_aborted")]
    # A reload closes the old page's connection first (detached); had the new page come first,
    # the takeover would have been named a reload.
    assert reasons[0][0] == "b0e01a1" and reasons[0][1] in ("detached", "reloaded")
    assert reasons[1] == ("b0e01a2", "taken_over")
    navigations = [e.get("navigation") for e in events_of(pdir, "browser_connected")]
    assert navigations[:2] == ["navigate", "reload"]
    detached = events_of(pdir, "browser_detached")
    assert [d["reason"] for d in detached[:2]] == ["disconnected", "other_window"]
    assert detached[0]["left"] is True  # the page said it was unloading: not a lost network


def test_a_start_counts_only_once_the_break_page_is_on_screen(protocol, page, tmp_path):
    """Keys typed through an episode's end once started the next one before its break page was
    drawn. Now every start follows its page's report, and a new block needs a deliberate key:
    one held from before the page showed does not count, nor a key pressed while holding it."""
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    pdir = data / record.id
    page.add_init_script(WATCH_BREAKS)
    with running_app(protocol, data) as app:
        _, session = to_break(page, app, token)
        start(page, session)
        # Tap Left through the episode's end and on (the smoke pause is 0.1 s) until the next
        # one starts.
        while len(session.outcomes()) < 1 or session.view().phase != "playing":
            page.keyboard.down("ArrowLeft")
            time.sleep(0.03)
            page.keyboard.up("ArrowLeft")
            time.sleep(0.03)
        # The block change: Up held from practice episode 2 into the break of block 1.
        page.keyboard.down("ArrowUp")
        finish(session, 2)
        wait_for(lambda: session.view().block_index == 1, 30, "the first copilot's break")
        wait_for(lambda: session.view().can_start, 60, "block 1 to be startable")
        for _ in range(3):  # keys pressed while Up is still held from before: not deliberate
            page.keyboard.down("ArrowLeft")
            time.sleep(0.05)
            page.keyboard.up("ArrowLeft")
            time.sleep(0.05)
        time.sleep(0.3)
        assert session.view().phase == "break", "a key held from before started a new block"
        page.keyboard.up("ArrowUp")
        page.keyboard.press("ArrowLeft")  # released and pressed again: deliberate
        wait_for(lambda: session.view().phase == "playing", 10, "the deliberate start")
        finish(session, 3)
        shown = page.evaluate("window.__breaks")
    starts = events_of(pdir, "episode_start")
    for s in starts:
        who = "on your own" if s["label"] is None else "with copilot " + s["label"]
        page_key = f"{s['episode']} {who}"
        assert page_key in shown, f"{s['episode_key']} started without its break page: {shown}"
        assert s["t"] * 1e3 > shown[page_key], f"{s['episode_key']} started before its page"
        # The pause ran from the page's report.
        assert s["break_s"] >= s["break_shown_s"] + protocol.pause_s - 1e-3


def test_idle_break_past_the_limit_is_abandoned(protocol, page, tmp_path):
    proto = dataclasses.replace(protocol, max_break_s=2.0)
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    record, token = store.create(proto)
    pdir = data / record.id
    with running_app(proto, data) as app:
        _, session = to_break(page, app, token)
        page.get_by_text("left idle for too long").wait_for(timeout=30_000)
        assert session.view().phase == "abandoned" and session.view().message == ABANDONED_TEXT
        (ev,) = events_of(pdir, "abandoned")
        assert ev["reason"] == "break_limit" and ev["elapsed_s"] >= 2.0 and ev["phase"] == "break"
        assert ev["last_seen"] is not None
        SessionLock(pdir).release()  # released: another server could take the participant
        assert participant_status(pdir, read_events(pdir)) == "abandoned"
        page.reload()  # the link now only says the session ended
        page.get_by_text("left idle for too long").wait_for(timeout=60_000)
    assert events_of(pdir, "phase")[-1]["phase"] == "abandoned"


def test_a_session_past_the_maximum_time_times_out_with_its_page_and_code(protocol, page, tmp_path):
    spec = RecruitmentSpec(
        "prolific", "PROLIFIC_PID", ("STUDY_ID", "SESSION_ID"), r"[0-9a-f]{24}",
        "https://app.prolific.com/submissions/complete?cc={code}",
        {"completion": "C1A2B3C4", "timed_out": "TIMEOUT1"},
    )  # fmt: skip
    proto = dataclasses.replace(protocol, max_session_s=3.0, recruitment=spec)
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    record, token = store.create(proto)
    pdir = data / record.id
    with running_app(proto, data) as app:
        page.goto(app.url(token))  # the session times out in consent, 3 s after it was built
        page.get_by_text("maximum time has passed").wait_for(timeout=60_000)
        page.get_by_text("TIMEOUT1").wait_for(timeout=10_000)  # the platform's code for it
        assert TIMED_OUT_TEXT.split("**")[1] in page.content()
        (ev,) = events_of(pdir, "timed_out")
        assert ev["reason"] == "session_limit" and ev["elapsed_s"] >= 3.0
        SessionLock(pdir).release()
        page.reload()  # the link now only says the session timed out, with the code
        page.get_by_text("maximum time has passed").wait_for(timeout=60_000)
        page.get_by_text("TIMEOUT1").wait_for(timeout=10_000)
    assert events_of(pdir, "phase")[-1]["phase"] == "timed_out"
    assert participant_status(pdir, read_events(pdir)) == "timed_out"
