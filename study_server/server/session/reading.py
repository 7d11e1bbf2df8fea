"""A pure reading of a participant's ``events.jsonl``: where their session stands.

``read_log`` takes the log's events (dicts, in order) and the participant's plan and returns
what a session resuming them needs (phase, position in the plan, attempt, outcomes so far, why
the last attempt was cut off, the attempts never finished, the break carried over a release)
and what the store and the registry judge them by (``status``, ``over_limits``). No thread, no
disk, no clock but the ``now`` it is given: resume is tested by feeding it lists of dicts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from study_server.event_log import Kind, phase_read
from study_server.server.plan import Slot
from study_server.server.session.limits import limit_passed
from study_server.server.session.phases import BREAK_PHASES, FINISHED_OR_ENDED, Phase

EPISODE_EVENTS = ("episode_start", "episode_end", "episode_aborted")
# Fields an unfinished attempt's ``episode_aborted`` copies from its ``episode_start``.
ATTEMPT_FIELDS = ("block", "condition", "label", "episode", "attempt")


def is_time(t: object) -> bool:
    return isinstance(t, int | float) and not isinstance(t, bool)


def last_phase(events: Sequence[dict]) -> Phase | None:
    """The phase the log last entered (None: none yet, a new participant); an older log's
    "debrief" (the survey written) is DONE (``event_log.phase_read``)."""
    phase = None
    for e in events:
        if e.get("type") == Kind.PHASE:
            phase = Phase(phase_read(e["phase"]))
    return phase


def cut_reason(events: Sequence[dict], start: dict) -> str:
    """Why the attempt of ``start`` (an unfinished ``episode_start`` of ``events``) never ended:
    ``recording_failed`` when its session stopped on a refused write (a full disk: the attempt
    could not be recorded), else ``server_restart`` (its server died)."""
    for e in events[next(i for i, e in enumerate(events) if e is start) + 1 :]:
        if e.get("type") == Kind.SESSION_OPEN:
            break
        if e.get("type") == Kind.RECORDING_FAILED:
            return "recording_failed"
    return "server_restart"


@dataclass(frozen=True)
class LogState:
    """Where a participant's log leaves them (see ``read_log``)."""

    phase: Phase | None  # the last phase entered; None: never connected
    started_wall: float | None  # unix time of the first phase (consent); None: none with a time
    last_t: float | None  # unix time of the log's last timed event
    pos: int = 0  # plan index of the next episode to play (= len(plan): all played)
    all_played: bool = False  # every planned episode ended
    attempt: int = 1  # the next episode's attempt number (1 + the attempts it already had)
    outcomes: tuple[tuple[int, str | None, str], ...] = ()  # (block, label, outcome) per end
    end_times: tuple[float, ...] = ()  # unix time of each episode_end that has one
    last_outcome: str | None = None  # what the break shows (None after a cut-off attempt)
    restart_reason: str | None = None  # why the last attempt did not end (None: it did)
    unfinished: tuple[dict, ...] = ()  # episode_start events with no end (``cut_reason``)
    carried_break_s: float = 0.0  # released mid-break: the break's length so far + time away

    @property
    def resumed_phase(self) -> Phase | None:
        """The phase a session built on this log goes on in: mid-game it is a break, or the
        survey after the last episode."""
        if self.phase in BREAK_PHASES:
            return Phase.SURVEY if self.all_played else Phase.BREAK
        return self.phase

    @property
    def status(self) -> str:
        """``new`` (never connected), the phase they finished or ended in (``done``,
        ``withdrawn``, ``abandoned``, ``screened_out``), else ``in_progress``."""
        if self.phase is None:
            return "new"
        if self.phase in FINISHED_OR_ENDED:
            return self.phase.value
        return "in_progress"

    def over_limits(self, max_session_s: float, max_break_s: float, now: float) -> bool:
        """Started, not finished, and a live session would have ended them by now: more than
        ``max_session_s`` since consent, or in a break with nothing recorded for more than
        ``max_break_s``. ``now``: unix time."""
        if self.status != "in_progress" or self.started_wall is None or self.last_t is None:
            return False
        break_s = now - self.last_t if self.phase in BREAK_PHASES else 0.0
        return (
            limit_passed(max_break_s, max_session_s, break_s, now - self.started_wall) is not None
        )


def read_log(events: Sequence[dict], plan: Sequence[Slot], now: float) -> LogState:
    """Where ``events`` (a participant's log, in order) leave a session over ``plan``.
    ``now``: unix time (a break released earlier counts the time since as break)."""
    phases = [e for e in events if e.get("type") == Kind.PHASE and is_time(e.get("t"))]
    timed = [e["t"] for e in events if is_time(e.get("t"))]
    base = LogState(
        phase=last_phase(events),
        started_wall=float(phases[0]["t"]) if phases else None,
        last_t=float(timed[-1]) if timed else None,
    )
    if base.phase is None:
        return base
    ends = [e for e in events if e.get("type") == Kind.EPISODE_END]
    starts = [e for e in events if e.get("type") == Kind.EPISODE_START]
    closed = {e["episode_key"] for e in events if e.get("type") in EPISODE_EVENTS[1:]}
    unfinished = tuple(e for e in starts if e["episode_key"] not in closed)
    done_slots = {(e["block"], e["episode"]) for e in ends}
    pos = 0
    while pos < len(plan) and (plan[pos].block, plan[pos].episode) in done_slots:
        pos += 1
    attempt = 1
    if pos < len(plan):
        slot = plan[pos]
        tried = [
            e["attempt"] for e in starts if (e["block"], e["episode"]) == (slot.block, slot.episode)
        ]
        attempt = max(tried, default=0) + 1
    # The last attempt was cut off (here or by the previous server): the break says so.
    episodes = [e for e in events if e.get("type") in EPISODE_EVENTS]
    restart_reason = cut_reason(events, unfinished[-1]) if unfinished else None
    if episodes and episodes[-1]["type"] == Kind.EPISODE_ABORTED:
        restart_reason = str(episodes[-1].get("reason"))
    last_outcome = ends[-1]["outcome"] if ends else None
    carried = 0.0
    last = events[-1]
    if last.get("type") == Kind.RELEASED and last.get("phase") == Phase.BREAK:
        # Let go mid-break (``Session.release``): the break limit counts the time away too.
        away = now - last["t"] if is_time(last.get("t")) else 0.0
        before = last.get("break_s")
        carried = max(0.0, away) + (before if is_time(before) else 0.0)
    return LogState(
        phase=base.phase,
        started_wall=base.started_wall,
        last_t=base.last_t,
        pos=pos,
        all_played=pos >= len(plan),
        attempt=attempt,
        outcomes=tuple((e["block"], e.get("label"), e["outcome"]) for e in ends),
        end_times=tuple(float(e["t"]) for e in ends if isinstance(e.get("t"), int | float)),
        last_outcome=None if restart_reason is not None else last_outcome,
        restart_reason=restart_reason,
        unfinished=unfinished,
        carried_break_s=carried,
    )
