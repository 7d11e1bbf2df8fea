"""Resume and status as data: the pure reading of an event log (``session.reading.read_log``)
fed lists of event dicts, with no session, no thread and no disk. The end-to-end kill tests
(tests/test_resume.py) check that a real session resumes where this reading says."""

from __future__ import annotations

import subprocess
import sys

from helpers import REPO

from study_server.server.aborts import REASONS
from study_server.server.idle import idle_past_limits
from study_server.server.live_status import LogTally
from study_server.server.plan import Slot
from study_server.server.protocol import load_protocol
from study_server.server.session import TRANSITIONS, Event, Phase
from study_server.server.session.limits import limit_passed
from study_server.server.session.reading import read_log
from study_server.server.session.texts import ABORT_WHY
from study_server.server.storage import status_from_events

# Practice (2 solo episodes), then one block of 2 with copilot "A".
PLAN = (
    Slot(0, 0, 1, 2, 60, None, None),
    Slot(1, 0, 2, 2, 60, None, None),
    Slot(2, 1, 1, 2, 60, "emp", "A"),
    Slot(3, 1, 2, 2, 60, "emp", "A"),
)
T0 = 1_800_000_000.0


def log(*rows: tuple) -> list[dict]:
    """(seconds after T0, type, fields) -> events with t and seq, as the recorder writes them."""
    return [{"t": T0 + dt, "seq": i, "type": kind, **f} for i, (dt, kind, f) in enumerate(rows)]


def phase(dt: float, to: str, prev: str = "consent") -> tuple:
    return (dt, "phase", {"phase": to, "prev": prev, "by": "x", "last_seen": None})


def start(dt: float, slot: Slot, attempt: int = 1) -> tuple:
    return (dt, "episode_start", {
        "episode_key": slot.key(attempt), "block": slot.block, "episode": slot.episode,
        "attempt": attempt, "condition": slot.condition, "label": slot.label, "seed": 7,
        "copilot_sha256": None,
    })  # fmt: skip


def end(dt: float, slot: Slot, outcome: str, attempt: int = 1) -> tuple:
    return (dt, "episode_end", {
        "episode_key": slot.key(attempt), "block": slot.block, "episode": slot.episode,
        "attempt": attempt, "label": slot.label, "outcome": outcome,
    })  # fmt: skip


def aborted(dt: float, slot: Slot, reason: str, attempt: int = 1) -> tuple:
    return (dt, "episode_aborted", {
        "episode_key": slot.key(attempt), "block": slot.block, "episode": slot.episode,
        "attempt": attempt, "reason": reason,
    })  # fmt: skip


def into_break() -> list[tuple]:
    return [(0, "created", {}), phase(1, "consent"), phase(2, "instructions"), phase(3, "break")]


def test_a_new_participant_starts_at_the_beginning():
    for events in ([], log((0, "created", {}))):
        s = read_log(events, PLAN, T0 + 10)
        assert s.phase is None and s.status == "new"
        assert (s.pos, s.attempt, s.outcomes, s.restart_reason) == (0, 1, (), None)
        assert not s.over_limits(1.0, 1.0, T0 + 1e6)  # never opened: the limits do not run


def test_an_episode_cut_off_by_a_dead_server_is_replayed_as_the_next_attempt():
    events = log(*into_break(), phase(4, "playing", "break"), start(4, PLAN[0]))
    s = read_log(events, PLAN, T0 + 10)
    assert s.phase == Phase.PLAYING and s.resumed_phase == Phase.BREAK
    assert [e["episode_key"] for e in s.unfinished] == ["b0e01a1"]
    assert (s.pos, s.attempt, s.restart_reason, s.last_outcome) == (0, 2, "server_restart", None)
    assert s.status == "in_progress"


def test_outcomes_position_and_the_last_aborts_reason():
    events = log(
        *into_break(),
        phase(4, "playing", "break"), start(4, PLAN[0]), end(9, PLAN[0], "crash"),
        phase(9, "break", "playing"),
        phase(10, "playing", "break"), start(10, PLAN[1]), aborted(11, PLAN[1], "hidden"),
        phase(11, "break", "playing"),
    )  # fmt: skip
    s = read_log(events, PLAN, T0 + 12)
    assert s.outcomes == ((0, None, "crash"),) and s.end_times == (T0 + 9,)
    assert (s.pos, s.attempt, s.restart_reason) == (1, 2, "hidden")
    assert s.last_outcome is None  # the break says why instead of the crash before
    assert s.unfinished == ()
    # The replay then ends: the break shows its outcome again, no restart notice.
    events += log(
        phase(20, "playing", "break"), start(20, PLAN[1], 2), end(25, PLAN[1], "success", 2)
    )
    s = read_log(events, PLAN, T0 + 30)
    assert (s.pos, s.attempt, s.restart_reason, s.last_outcome) == (2, 1, None, "success")


def test_after_the_last_episode_the_session_resumes_in_the_survey():
    rows = [*into_break()]
    for i, slot in enumerate(PLAN):
        rows += [start(10 * i + 4, slot), end(10 * i + 9, slot, "timeout")]
    events = log(*rows, phase(50, "playing", "break"))
    s = read_log(events, PLAN, T0 + 60)
    assert s.all_played and s.pos == len(PLAN) and s.resumed_phase == Phase.SURVEY
    assert [o[2] for o in s.outcomes] == ["timeout"] * 4


def test_a_break_released_from_memory_carries_its_length_and_the_time_away():
    events = log(*into_break(), (13, "released", {"reason": "unattended", "phase": "break",
                                                   "break_s": 10.0}))  # fmt: skip
    s = read_log(events, PLAN, T0 + 13 + 30)
    assert s.carried_break_s == 40.0
    assert read_log(events[:-1], PLAN, T0 + 100).carried_break_s == 0.0  # not released


def test_status_and_limits_of_a_participant_who_is_not_live():
    brk, ses = 600.0, 3600.0
    in_break = log(*into_break())
    assert not read_log(in_break, PLAN, T0).over_limits(ses, brk, T0 + 3 + brk - 1)
    assert read_log(in_break, PLAN, T0).over_limits(ses, brk, T0 + 3 + brk + 1)
    in_survey = log(*into_break(), phase(4, "survey", "break"))
    assert not read_log(in_survey, PLAN, T0).over_limits(ses, brk, T0 + brk + 100)
    assert read_log(in_survey, PLAN, T0).over_limits(ses, brk, T0 + 1 + ses + 1)
    for final in ("done", "withdrawn", "abandoned", "screened_out"):
        ended = log(*into_break(), phase(4, final, "break"))
        s = read_log(ended, PLAN, T0)
        assert s.status == final
        assert not s.over_limits(ses, brk, T0 + 10 * ses)  # finished or ended: never idle


def test_a_survey_on_disk_is_finished_and_an_older_logs_debrief_reads_as_done():
    """Submitting the survey ends the session (issue 27): the machine goes SURVEY -> DONE, and a
    log an older server left in "debrief" (entered once the survey was written, then the page
    closed before its Finish button) reads as done, for resume, the store and the monitor."""
    assert TRANSITIONS[(Phase.SURVEY, Event.SUBMIT_SURVEY)] == Phase.DONE
    assert "debrief" not in {p.value for p in Phase}
    survey = (5, "survey", {"answers": {"A.control": 4}})
    for old in (True, False):
        rows = [*into_break(), phase(4, "survey", "break"), survey]
        rows.append(phase(6, "debrief", "survey") if old else phase(6, "done", "survey"))
        events = log(*rows)
        s = read_log(events, PLAN, T0)
        assert (s.phase, s.status, s.resumed_phase) == (Phase.DONE, "done", Phase.DONE)
        assert not s.over_limits(3600.0, 600.0, T0 + 1e6)  # never counted as idle or abandoned
        assert status_from_events(events) == "done"
        tally = LogTally()
        for e in events:
            tally.add(e)
        assert tally.phase == "done"  # the monitor's "Today" row


def test_the_break_limit_is_judged_before_the_session_limit():
    assert limit_passed(10, 100, 11, 101) == ("break_limit", 10, 11)
    assert limit_passed(10, 100, 5, 101) == ("session_limit", 100, 101)
    assert limit_passed(10, 100, 10, 100) is None


def test_every_abort_reason_has_a_sentence_for_the_participant():
    assert set(ABORT_WHY) == set(REASONS)


def test_a_screened_out_participant_is_never_idle_by_the_log_either(tmp_path):
    """One rule for "abandoned": a live session never abandons a screened-out participant
    (TRANSITIONS), and the log's judge of a participant who is not live agrees."""
    protocol = load_protocol(REPO / "protocols" / "smoke.toml", check_files=False)
    events = log((0, "created", {}), phase(1, "device_check"), phase(2, "screened_out"))
    later = T0 + 10 * protocol.max_session_s
    assert not idle_past_limits(events, protocol, later)
    assert (Phase.SCREENED_OUT, Event.ABANDON) not in TRANSITIONS
    unfinished = log((0, "created", {}), phase(1, "device_check"))
    assert idle_past_limits(unfinished, protocol, later)  # the same log before its verdict is


def test_the_pure_rooms_import_without_the_runtime():
    """storage (assignment) and idle read logs through session.reading: that must not load the
    game loop, torch or rerun (it once made every ``participant new`` import them all)."""
    code = (
        "import sys, study_server.server.storage, study_server.server.idle\n"
        "heavy = [m for m in ('torch', 'rerun', 'study_server.server.session.core')"
        " if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_the_package_exports_what_it_names():
    import study_server.server.session as package

    assert sorted(package.__all__) == sorted(package._WHERE)
    for name in package.__all__:
        assert getattr(package, name) is not None
