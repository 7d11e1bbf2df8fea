"""The experimenter's live monitor (``serve --monitor-port``): the board's rows from real sessions
and their event logs, and in a real browser the table, the watched game and the key check.

Real parts throughout: the real ``StudyApp`` and ``MonitorApp`` (two viser servers in this
process), real ``Session``s driven by the scripted participant (``bot.drive`` with ``PilotKeys``)
against the same registry, headless Debian Chromium on the monitor page.

``STUDY_SCREENSHOTS=1`` also writes the monitor's table and watch view to docs/screenshots/
(``test_screenshots_of_the_monitor``).
"""

from __future__ import annotations

import dataclasses
import re
import threading
import time

import numpy as np
import pytest
from helpers import (
    MONITOR_CELLS,
    MONITOR_LANDER,
    MONITOR_LANDER_SHOWN,
    running_app,
    start_practice,
    wait_for,
)

from study_server.copilot.full_pilot import make_pilot
from study_server.experimenter.bot import drive
from study_server.paths import FULL_PILOT
from study_server.server.game_loop import AcceleratedClock, PilotKeys
from study_server.server.live_status import EventTail, LogTally, StatusBoard
from study_server.server.page_quality import PageQuality
from study_server.server.registry import SessionRegistry
from study_server.server.storage import ParticipantStore
from study_server.web.monitor import REFUSED_TEXT, MonitorApp, table_html

# ---------------------------------------------------------------- the board


def test_event_tail_reads_only_what_was_appended(tmp_path):
    log = tmp_path / "events.jsonl"
    log.write_text('{"type": "a"}\n{"type": "b"}\n{"type": "c"')  # the last line torn
    tail = EventTail(log)
    assert tail.read() == ([{"type": "a"}, {"type": "b"}], False)
    assert tail.read() == ([], False)
    with open(log, "a") as f:
        f.write(', "x": 1}\nnot json\n{"type": "d"}\n')
    assert tail.read() == ([{"type": "c", "x": 1}, {"type": "d"}], False)
    log.write_text('{"type": "e"}\n')  # another, shorter file: read from its start
    assert tail.read() == ([{"type": "e"}], True)
    log.unlink()
    assert tail.read() == ([], False)


def test_tally_counts_what_the_experimenter_asks_about():
    t = LogTally()
    for e in [
        {"type": "phase", "phase": "break", "t": 1.0},
        {"type": "browser_connected", "client": 1},
        {"type": "browser_detached", "reason": "disconnected"},
        {"type": "browser_connected", "client": 2},
        {"type": "browser_detached", "reason": "other_window"},
        {"type": "browser_connected", "client": 3},
        {"type": "browser_rtt", "rtt_ms": 12.5},
        {"type": "episode_aborted", "reason": "hidden"},
        {"type": "episode_end", "outcome": "crash", "fps": 47.0, "rtt_median_ms": None},
        {"type": "finetune", "updates": 60, "seconds": 0.21, "t": 5.0},
        {"type": "error", "where": "finetune", "message": "RuntimeError: boom"},
    ]:
        t.add(e)
    assert (t.disconnects, t.aborted, t.errors, t.page) == (1, 1, 1, True)
    assert (t.rtt_ms, t.fps, t.last_outcome) == (12.5, 47.0, "crash")
    assert (t.phase, t.last_t) == ("break", 5.0)
    assert t.finetune_failed and t.last_finetune == "60 updates in 0.2 s"
    assert t.last_error == "RuntimeError: boom"


def test_page_quality_keeps_the_latest_report_outside_episodes():
    q = PageQuality()
    assert q.latest() == (None, None)
    q.rtt(20.0)
    q.frames(30, 1000.0, 0.0, "")
    assert q.latest() == (20.0, 30.0)
    assert q.finish()["rtt_samples"] is None  # no episode counted them


def test_board_follows_a_session_to_today(protocol, tmp_path):
    """Rows from a real session and its log: phase and block as it goes, the page's latest
    measurements, and once done the participant moves to today's list; a new board (a restarted
    server) finds them there from the log alone."""
    store = ParticipantStore(tmp_path)
    record, token = store.create(protocol)
    registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
    try:
        board = StatusBoard(registry)
        assert board.refresh() == ([], [])
        session = registry.get(token, keys=PilotKeys(make_pilot("noop", FULL_PILOT, 0)))
        (row,), today = board.refresh()
        assert (row.participant_id, row.phase, row.block, today) == (record.id, "consent", "", [])
        session.seen()
        session.quality.rtt(33.0)
        session.accept_consent()
        session.finish_instructions()
        session.recorder.event("browser_detached", client=1, reason="disconnected", left=False)
        (row,), _ = board.refresh()
        assert (row.phase, row.block, row.episode) == ("break", "Practice", "1 of 2")
        assert row.rtt_ms == 33.0
        assert row.disconnects == 1 and row.last_seen_s is not None and row.last_seen_s < 60
        assert board.session(record.id) is session
        drive(session, np.random.default_rng(0), 120)
        session.wait_idle(60)
        active, (done,) = board.refresh()
        assert active == [] and done.participant_id == record.id and done.phase == "done"
        assert done.finetune.endswith(" s") and board.session(record.id) is None
    finally:
        registry.close_all()
    again = StatusBoard(SessionRegistry(store, protocol))
    active, (done,) = again.refresh()
    assert active == []
    assert (done.participant_id, done.phase, done.disconnects) == (record.id, "done", 1)


def test_the_table_escapes_every_cell(protocol, tmp_path):
    from study_server.server.live_status import ParticipantStatus

    row = ParticipantStatus("P001", "break", live=True, last_error="<script>alert(1)</script>")
    text = table_html([row], "In session", "active")
    assert "<script>" not in text and "&lt;script&gt;" in text
    assert 'data-pid="P001"' in text and 'data-phase="break"' in text


# ---------------------------------------------------------------- in a real browser

ROW_PHASE = """(pid) => { const r = document.querySelector(`#active tr[data-pid="${pid}"]`);
  return r ? r.dataset.phase : null; }"""
TODAY_PHASE = ROW_PHASE.replace("#active", "#today")


def _phase_shown(page, pid, phase, table=ROW_PHASE, timeout=20.0):
    wait_for(lambda: page.evaluate(table, pid) == phase, timeout, f"{pid} shown as {phase}")


@pytest.mark.browser
def test_monitor_shows_the_table_and_the_game_live(protocol, page, tmp_path):
    longer = dataclasses.replace(
        protocol, practice=dataclasses.replace(protocol.practice, max_steps=250)
    )
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    record, token = store.create(longer)
    pid = record.id
    with running_app(longer, data) as app:
        monitor = MonitorApp(app.registry, port=0, refresh_s=0.3)
        stop = threading.Event()
        bot = None
        try:
            session = app.registry.get(token, keys=PilotKeys(make_pilot("full", FULL_PILOT, 0)))
            page.goto(monitor.url())
            page.locator("#active").wait_for(timeout=30_000)
            _phase_shown(page, pid, "consent")
            session.accept_consent()
            _phase_shown(page, pid, "instructions")
            session.finish_instructions()
            _phase_shown(page, pid, "break")
            row = page.locator(f'#active tr[data-pid="{pid}"]').inner_text()
            assert "Practice" in row and "1 of 2" in row

            # Watch: the dropdown lists the participant; the lander moves as they fly.
            client = wait_for(lambda: next(iter(monitor.clients.values()), None), 10, "client")
            pick = page.locator("input[role='combobox']:visible").first  # the Watch dropdown
            pick.click(timeout=10_000)
            page.get_by_role("option", name=pid).click(timeout=10_000)
            wait_for(lambda: client.watched == pid, 10, "the watch choice")
            bot = threading.Thread(
                target=drive, args=(session, np.random.default_rng(0), 120, stop), daemon=True
            )
            bot.start()
            _phase_shown(page, pid, "playing")
            page.wait_for_function(MONITOR_LANDER_SHOWN, timeout=20_000)
            a = page.evaluate(MONITOR_LANDER)
            time.sleep(0.5)
            b = page.evaluate(MONITOR_LANDER)
            assert a[0] and b[0] and a[1:] != b[1:], "the watched lander did not move"
            assert client.renderer.frames_drawn > 10
            # The participant finishes: they move to today's list, and the watch stops.
            bot.join(120)
            assert session.view().phase == "done"
            _phase_shown(page, pid, "done", TODAY_PHASE)
            assert page.evaluate(ROW_PHASE, pid) is None
            wait_for(lambda: client.watched is None, 10, "the watch to stop")
        finally:
            stop.set()
            if bot is not None:
                bot.join(30)
            monitor.stop()


class _Hovering:
    """The full pilot, with the main engine forced on whenever the lander sinks below the pad's
    height + 0.4: it never lands, so the episode is still in flight when the test looks (a full
    pilot alone landed before the watch view was drawn on a loaded CI machine)."""

    def __init__(self, pilot):
        self.pilot = pilot

    def reset(self, seed=None, keep_memory=False):
        self.pilot.reset(seed)

    def act(self, obs):
        a = int(self.pilot.act(obs))
        return a % 3 + 3 if obs[1] < 0.4 and obs[3] < 0 else a


@pytest.mark.browser
def test_screenshots_of_the_monitor(protocol, new_page, tmp_path, screenshot):
    """The table with a participant's row while a bot plays, then the watch view (the link's
    ``&w=``) drawing their game in flight."""
    longer = dataclasses.replace(
        protocol, practice=dataclasses.replace(protocol.practice, max_steps=1000)
    )
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(longer)
    pid = record.id
    page = new_page(1280, 800)
    with running_app(longer, data) as app:
        monitor = MonitorApp(app.registry, port=0, refresh_s=0.3)
        stop = threading.Event()
        keys = PilotKeys(_Hovering(make_pilot("full", FULL_PILOT, 0)))
        session = app.registry.get(token, keys=keys)
        bot = threading.Thread(
            target=drive, args=(session, np.random.default_rng(0), 120, stop), daemon=True
        )
        try:
            bot.start()
            page.goto(monitor.url())
            page.locator("#active").wait_for(timeout=30_000)
            _phase_shown(page, pid, "playing")
            assert "Practice" in page.locator(f'#active tr[data-pid="{pid}"]').inner_text()
            screenshot(page, "monitor_table", settle_s=0.2)
            page.goto(monitor.url(watch=pid))
            page.get_by_text(f"Watching {pid}: playing").first.wait_for(timeout=30_000)
            page.wait_for_function(MONITOR_LANDER_SHOWN, timeout=20_000)
            # The hovering pilot can still drift off the screen (one did, after 6.7 s, on a CI
            # run): then the bot starts the next episode, in flight again a moment later.
            deadline = time.monotonic() + 30
            while session.view().phase != "playing" and time.monotonic() < deadline:
                time.sleep(0.05)
            assert session.view().phase == "playing"
            page.wait_for_function(MONITOR_LANDER_SHOWN, timeout=20_000)
            screenshot(page, "monitor_watch", settle_s=0.3)
            # The watch view keeps the participant's row; the episode may have ended during the
            # screenshot of a loaded page (it once had), and the bot then flies the next one.
            _phase_shown(page, pid, "playing")
        finally:
            stop.set()
            bot.join(30)
            monitor.stop()


@pytest.mark.browser
def test_monitor_shows_what_the_participants_page_measures(protocol, browser, tmp_path):
    """A participant in a real page: their row says the page is open, when it last spoke, its
    round trip and frame rate; closing it counts a disconnect."""
    longer = dataclasses.replace(
        protocol, practice=dataclasses.replace(protocol.practice, max_steps=500)
    )
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(longer)
    with running_app(longer, data) as app:
        monitor = MonitorApp(app.registry, port=0, refresh_s=0.3)
        participant, watcher = browser.new_page(), browser.new_page()
        try:
            start_practice(participant, app, token)
            watcher.goto(monitor.url())

            def measured():
                c = watcher.evaluate(MONITOR_CELLS, record.id)
                ok = c and c["page"] == "open" and c["round trip"] and c["fps"]
                return c if ok and c["last seen"].endswith("s ago") else None

            cells = wait_for(measured, 40, "the page's measurements in the row")
            assert re.fullmatch(r"\d+ ms", cells["round trip"]) and int(cells["fps"]) > 0
            assert cells["phase"] in ("playing", "break") and cells["disconnects"] == "0"
            participant.close()
            wait_for(
                lambda: (c := watcher.evaluate(MONITOR_CELLS, record.id)) and c["page"] == "-"
                and c["disconnects"] == "1", 30, "the disconnect",
            )  # fmt: skip
        finally:
            watcher.close()
            if not participant.is_closed():
                participant.close()
            monitor.stop()


@pytest.mark.browser
def test_monitor_refuses_a_link_without_its_key(protocol, browser, tmp_path):
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    with running_app(protocol, data) as app:
        app.registry.get(token)  # someone in session: their id must not reach a refused page
        monitor = MonitorApp(app.registry, port=0, refresh_s=0.3)
        try:
            base = monitor.url().split("?")[0]
            for url in (base, base + "?k=", base + "?k=" + "x" * len(monitor.secret)):
                page = browser.new_page()
                try:
                    page.goto(url)
                    page.get_by_text("Refused.").wait_for(timeout=30_000)
                    time.sleep(1.0)  # a few board refreshes
                    body = page.evaluate("() => document.body.innerText")
                    assert record.id not in body and page.locator("#active").count() == 0
                finally:
                    page.close()
            # (A closed page's client is gone from ``clients``: the count stays.)
            assert monitor.refusals >= 3
            assert not any(c.authorized for c in monitor.clients.values())
            assert REFUSED_TEXT.startswith("**Refused.**")
            page = browser.new_page()  # the printed link works
            try:
                page.goto(monitor.url())
                page.locator(f'#active tr[data-pid="{record.id}"]').wait_for(timeout=30_000)
            finally:
                page.close()
        finally:
            monitor.stop()


def test_a_participant_released_in_a_break_stays_in_session_until_they_end(protocol, tmp_path):
    """Before: let go from memory in a break, they showed under "Today: finished, abandoned or
    gone" while their link would rebuild them where they were."""
    store = ParticipantStore(tmp_path)
    record, token = store.create(protocol)
    registry = SessionRegistry(store, protocol, release_after_s=0.0)
    try:
        board = StatusBoard(registry)
        session = registry.get(token)
        session.accept_consent()
        session.finish_instructions()
        session.wait_idle(60)
        wait_for(lambda: record.id in registry.release_due() or not registry.live(), 30, "release")
        assert registry.live() == []
        (row,), today = board.refresh()
        assert today == [] and row.participant_id == record.id and row.released
        assert row.phase == "break" and not row.live and board.session(record.id) is None
        assert "released from memory" in table_html([row], "In session", "active")
        # Their link again: in memory, and still the one row in session.
        session = registry.get(token)
        (row,), today = board.refresh()
        assert row.live and not row.released and today == []
    finally:
        registry.close_all()
    # Past the break limit with no word from them: gone (what idle.py judges from the log).
    later = StatusBoard(SessionRegistry(store, protocol))
    active, (gone,) = later.refresh(now=time.time() + protocol.max_break_s + 60)
    assert active == [] and gone.participant_id == record.id and not gone.released


@pytest.mark.browser
def test_a_watch_link_opened_early_follows_the_participant_when_they_arrive(
    protocol, browser, tmp_path
):
    """``&w=P001`` before P001's link is opened: the page says it waits, then follows them;
    ``&w=`` of an ID this study does not have says so. Before: "Watching nobody." either way,
    and it stayed so."""
    data = tmp_path / "participants"
    store = ParticipantStore(data)
    record, token = store.create(protocol)
    with running_app(protocol, data) as app:
        monitor = MonitorApp(app.registry, port=0, refresh_s=0.3)
        try:
            early = browser.new_context().new_page()
            early.goto(monitor.url(watch=record.id))
            early.get_by_text(f"Waiting for {record.id}").first.wait_for(timeout=30_000)
            unknown = browser.new_context().new_page()
            unknown.goto(monitor.url(watch="P999"))
            unknown.get_by_text("No participant P999").first.wait_for(timeout=30_000)
            session = app.registry.get(token)  # they arrive
            early.get_by_text(f"Watching {record.id}").first.wait_for(timeout=30_000)
            clients = list(monitor.clients.values())
            assert any(c.watched == record.id for c in clients)
            assert session.view().phase == "consent"
            early.context.close()
            unknown.context.close()
        finally:
            monitor.stop()
