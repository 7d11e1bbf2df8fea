"""Long studies in flat memory: the registry lets a session go (its copilots, worker and recorder
threads) once it has ended or no page has followed it for ``release_after_s``, never while it is
busy, and the next ``get`` rebuilds it from disk where it was. (Resuming a released session:
tests/test_resume.py.)"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from helpers import (
    full_pilot,
    open_session,
    os_threads,
    running_app,
    shipped_smoke,
    smoke_protocol,
    wait_for,
    wait_view,
)

from study_server.copilot.full_pilot import make_pilot
from study_server.experimenter.bot import drive
from study_server.server.game_loop import AcceleratedClock, PilotKeys
from study_server.server.protocol import load_protocol
from study_server.server.recorder import read_events
from study_server.server.registry import SessionRegistry
from study_server.server.session import Phase
from study_server.server.storage import ParticipantStore


@pytest.mark.slow
def test_sessions_are_released_when_done_threads_and_sessions_back_to_baseline(tmp_path):
    """Bots one after another through one registry (as a study's server sees them): after each
    one is done, no session is live and the process has the threads it had before."""
    protocol = load_protocol(smoke_protocol(tmp_path))
    fp = full_pilot(tmp_path)
    store = ParticipantStore(tmp_path / "participants")
    registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
    python_threads, os_counts, done = [], [], []
    try:
        for i in range(3):
            _, token = store.create(protocol)
            session = registry.get(token, keys=PilotKeys(make_pilot("laggy", fp, seed=i)))
            drive(session, np.random.default_rng(i), timeout_s=120)
            wait_for(lambda: registry.live() == [], what="the done session to be released")
            wait_for(lambda s=session: not s._worker.is_alive(), what="its worker to end")
            # tqdm's monitor thread is the library's one for the whole process, started with
            # the first progress bar whenever that comes (once, with the third bot): not ours.
            python_threads.append(sum(t.name != "tqdm_monitor" for t in threading.enumerate()))
            os_counts.append(sum(os_threads().values()))
            done.append(session)
    finally:
        registry.close_all()
    # No more threads after every participant (the registry's release thread among them): a
    # leak grows the count with each one; a thread another test left ending may still count at
    # the first (under pytest-xdist the tests before this one differ).
    threads = [t.name for t in threading.enumerate()]
    assert python_threads[2] <= python_threads[1] <= python_threads[0], (python_threads, threads)
    assert os_counts[2] <= os_counts[0] + 1, os_counts  # one may be ending as we count
    for s in done:
        events = read_events(store.dir(s.participant_id))
        assert events[-1]["type"] == "released" and events[-1]["reason"] == "ended"
        assert [e["phase"] for e in events if e["type"] == "phase"][-1] == "done"
        assert not any(cc.loaded for cc in s._copilots.values())  # the replay buffers freed
    # A done participant's link still works: the session comes back from disk, done.
    again = registry.get(token)
    try:
        assert again is not done[-1] and again.view().phase == Phase.DONE
    finally:
        registry.close_all()


def test_a_followed_session_is_kept_and_a_left_one_released_between_episodes(tmp_path):
    """A page (a listener) keeps its session; once it is gone for ``release_after_s`` the
    session goes, but never mid-episode nor mid-fine-tune: the episode and its fine-tune are
    recorded first."""
    protocol = load_protocol(smoke_protocol(tmp_path))
    store = ParticipantStore(tmp_path / "participants")
    record, token = store.create(protocol)
    registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock, release_after_s=0.3)
    keys = PilotKeys(make_pilot("noop", full_pilot(tmp_path), seed=0))
    try:
        s = registry.get(token, keys=keys)
        unsubscribe = s.add_listener(lambda kind, payload: None)  # the page
        s.accept_consent()
        s.finish_instructions()
        for _ in range(3):  # practice x 2, then the first copilot's first episode
            wait_view(s, lambda v: v.can_start)  # reporting each break on screen, as a page
            time.sleep(0.5)  # longer than release_after_s: a followed session stays
            assert registry.live() == [s]
            n = len(s.outcomes())
            assert s.press_start()
            if n == 2:
                unsubscribe()  # the page goes while the copilot flies
            wait_for(lambda n=n: len(s.outcomes()) > n)
        wait_for(lambda: registry.live() == [], what="the release")
    finally:
        registry.close_all()
    events = read_events(store.dir(record.id))
    types = [e["type"] for e in events]
    released = types.index("released")
    assert events[released]["reason"] == "unattended" and events[released]["phase"] == "break"
    assert "episode_end" in types[:released] and types[released - 1] != "episode_end"
    assert "finetune" in types[:released] and "episode_aborted" not in types
    assert types[released + 1 :] == []


def _let_go_mid_break(tmp_path):
    """A participant at their first break (``max_break_s`` 3) whose page left, their session
    released: (store, record, token, registry); the caller closes the registry."""
    protocol = load_protocol(
        smoke_protocol(tmp_path, **{"pause_s = 0.1": "pause_s = 0.1\nmax_break_s = 3"})
    )
    store = ParticipantStore(tmp_path / "participants")
    record, token = store.create(protocol)
    registry = SessionRegistry(store, protocol, release_after_s=0.2)  # the real clock
    try:
        s = registry.get(token)
        unsubscribe = s.add_listener(lambda kind, payload: None)
        s.accept_consent()
        s.finish_instructions()
        wait_view(s, lambda v: v.can_start)
        unsubscribe()
        wait_for(lambda: registry.live() == [], what="the release")
    except BaseException:
        registry.close_all()
        raise
    return store, record, token, registry


def test_a_break_let_go_keeps_counting_against_the_break_limit(tmp_path):
    """Released mid-break, the break goes on while the participant is away: reopened past
    ``max_break_s``, the session is abandoned with the whole break's length, as a session kept
    live would have been (a fresh break would give the participant the limit again)."""
    store, record, token, registry = _let_go_mid_break(tmp_path)
    try:
        time.sleep(8.0)  # away longer than the limit
        s = registry.get(token)
        s.add_listener(lambda kind, payload: None)  # the page, back
        wait_view(s, lambda v: v.phase == Phase.ABANDONED, timeout=30, page=False)
    finally:
        registry.close_all()
    events = read_events(store.dir(record.id))
    (abandoned,) = [e for e in events if e["type"] == "abandoned"]
    assert abandoned["reason"] == "break_limit" and abandoned["elapsed_s"] >= 8.0


def test_a_break_let_go_and_never_reopened_is_recorded_as_abandoned(tmp_path):
    """Released mid-break and never opened again (before: unfinished in the log for ever), the
    participant is recorded as abandoned once the break passes ``max_break_s``, with the whole
    break's length, and the session so built is let go again."""
    store, record, token, registry = _let_go_mid_break(tmp_path)
    try:
        pdir = store.dir(record.id)
        wait_for(lambda: any(e["type"] == "abandoned" for e in read_events(pdir)), 40,
              "the abandoned event")  # fmt: skip
        wait_for(lambda: registry.live() == [], what="the woken session to be let go")
    finally:
        registry.close_all()
    events = read_events(pdir)
    (abandoned,) = [e for e in events if e["type"] == "abandoned"]
    assert abandoned["reason"] == "break_limit" and abandoned["elapsed_s"] >= 3.0
    assert [e["phase"] for e in events if e["type"] == "phase"][-1] == "abandoned"
    assert [e["reason"] for e in events if e["type"] == "released"] == ["unattended"]
    assert events[-1]["type"] == "phase"  # nothing after it (an ended session's release is not)


def test_participants_an_earlier_run_left_unfinished_are_watched(tmp_path):
    """A server stopped mid-break (no release: its sessions were closed) leaves the participant
    unfinished; the next run's ``watch_unfinished`` finds them and ends them once past the
    limit, and leaves the finished and the never-started alone."""
    protocol = load_protocol(
        smoke_protocol(tmp_path, **{"pause_s = 0.1": "pause_s = 0.1\nmax_break_s = 3"})
    )
    store = ParticipantStore(tmp_path / "participants")
    record, token = store.create(protocol)
    store.create(protocol)  # never opened
    first = SessionRegistry(store, protocol)
    try:
        s = first.get(token)
        s.accept_consent()
        s.finish_instructions()
        wait_view(s, lambda v: v.can_start)
    finally:
        first.close_all()  # the server stops
    second = SessionRegistry(store, protocol)
    try:
        assert second.watch_unfinished() == 1
        pdir = store.dir(record.id)
        wait_for(lambda: any(e["type"] == "abandoned" for e in read_events(pdir)), 40,
              "the abandoned event")  # fmt: skip
    finally:
        second.close_all()


@pytest.mark.parametrize("value", ["0", "-1", "nan"])
def test_serve_refuses_a_release_time_that_is_not_positive(value, tmp_path):
    from study_server.web.serve import ServeConfig

    cfg = ServeConfig(data=tmp_path / "participants", port=0, release_after_s=float(value))
    with pytest.raises(SystemExit, match="release-after-s"):
        cfg.run()


@pytest.mark.browser
def test_a_page_showing_the_end_lets_its_session_go_and_a_reload_shows_it_again(page, tmp_path):
    """A real page follows its participant to the end: the server releases the done session
    at once (the page is let go, still showing the thank-you text), and a reload rebuilds it
    from disk, done."""
    protocol = shipped_smoke()
    data = tmp_path / "participants"
    record, token = ParticipantStore(data).create(protocol)
    with running_app(protocol, data) as app:
        client = open_session(page, app, token)
        session = client.session
        drive(session, np.random.default_rng(0), timeout_s=300)  # no key held: noop flights
        wait_for(lambda: app.registry.live() == [], 30, "the done session to be released")
        wait_for(lambda: client.session is None, 10, "the page to let it go")
        assert not session._worker.is_alive()
        page.get_by_text("Thank you!").wait_for(timeout=10_000)
        page.reload()
        # The rebuilt session is done too, so it is let go again as soon as it is shown.
        wait_for(lambda: sum(e["type"] == "released" for e in read_events(data / record.id)) == 2,
             60, "the rebuilt session to be released")  # fmt: skip
        page.get_by_text("Thank you!").wait_for(timeout=30_000)
    events = read_events(data / record.id)
    assert [e["reason"] for e in events if e["type"] == "released"] == ["ended", "ended"]
    resumed = [e for e in events if e["type"] == "resumed"]
    assert [(e["phase"], e["recorded_phase"]) for e in resumed] == [("done", "done")]


def test_a_participant_of_an_older_protocol_goes_on_with_its_copy_loaded_once(tmp_path, caplog):
    """The study's protocol changed after a participant was created: their session runs their
    own copy (sha256 checked), and rebuilding it (after a release, or to check a dormant log's
    limits every few seconds) does not load and announce the copy again each time."""
    old = load_protocol(smoke_protocol(tmp_path))
    store = ParticipantStore(tmp_path / "participants")
    record, token = store.create(old)
    new = load_protocol(
        smoke_protocol(tmp_path, **{"pause_s = 0.1": "pause_s = 0.2"}), allow_outside=True
    )
    assert new.sha256 != old.sha256
    registry = SessionRegistry(store, new)
    try:
        with caplog.at_level("WARNING", logger="study_server.server.registry"):
            for _ in range(3):
                s = registry.get(token)
                assert s.protocol.sha256 == record.protocol_sha256 == old.sha256
                registry.drop(record.id)
        assert caplog.text.count("was created under protocol") == 1
    finally:
        registry.close_all()
