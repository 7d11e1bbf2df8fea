"""What the experimenter's monitor shows of each participant (``ParticipantStatus``), and the
board that keeps them (``StatusBoard``); the page itself is ``web/monitor.py``.

Each row comes from three places, each the one that holds the fact:
- the live ``Session``: ``view()`` (phase, block, episode, fine-tune running, a failed job) and
  ``last_seen()`` (memory only: the log has it at most once a minute);
- the session's ``PageQuality.latest()``: the page's last round trip and frame rate;
- the participant's ``events.jsonl``, read incrementally (``EventTail``: only the bytes appended
  since the last read, a torn last line kept for the next read): disconnects, aborted episodes,
  fine-tunes, errors, whether a page is attached. The log is the record, so the counts include
  what happened before a server restart, and reading it never touches the session.

Rows carry the copilot's neutral label, not its condition: the experimenter may be blind to the
conditions too (an error's message is shown as recorded, whatever it names).

A participant leaves the active list for ``today`` once their session ended (done, withdrawn,
abandoned) or the registry dropped it; participants whose log changed since local midnight are
in ``today`` from the start, so a restarted server still lists the day's earlier sessions.
"""

from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from study_server.event_log import Kind, phase_read
from study_server.server.registry import SessionRegistry
from study_server.server.session import Phase, Session
from study_server.server.storage import PID_RE

# Phases after which a participant moves to today's list.
FINISHED = (Phase.DONE, Phase.WITHDRAWN, Phase.ABANDONED, Phase.TIMED_OUT, Phase.SCREENED_OUT)


class EventTail:
    """The events appended to one ``events.jsonl`` since the last ``read``."""

    def __init__(self, path: Path):
        self.path = path
        self._offset = 0
        self._partial = b""

    def read(self) -> tuple[list[dict], bool]:
        """(new complete events, whether the file was replaced and read again from its start)."""
        try:
            with open(self.path, "rb") as f:
                restarted = os.fstat(f.fileno()).st_size < self._offset
                if restarted:  # shorter than what we read: another file now (a deletion)
                    self._offset, self._partial = 0, b""
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return [], False
        self._offset += len(data)
        lines = (self._partial + data).split(b"\n")
        self._partial = lines.pop()  # "" after a complete line; a torn line waits
        events = []
        for line in lines:
            try:
                e = json.loads(line)
            except ValueError:
                continue
            if isinstance(e, dict):
                events.append(e)
        return events, restarted


@dataclass
class LogTally:
    """What the monitor counts in one participant's event log."""

    disconnects: int = 0  # browser_detached with reason "disconnected"
    aborted: int = 0  # episode_aborted
    errors: int = 0
    last_error: str = ""
    finetunes: int = 0
    last_finetune: str = ""  # "<updates> updates in <seconds> s"
    finetune_failed: bool = False  # the last fine-tune failed (no good one since)
    page: bool = False  # a browser is attached (browser_connected since the last detach)
    phase: str | None = None  # the last recorded phase
    last_outcome: str | None = None
    episodes: int = 0  # episode_end
    rtt_ms: float | None = None  # the last one recorded (browser_rtt, episode_end's median)
    fps: float | None = None  # the last episode's
    last_t: float | None = None  # unix time of the last event

    def add(self, e: dict) -> None:
        kind = e.get("type")  # the log's vocabulary: event_log
        t = e.get("t")
        if isinstance(t, int | float) and not isinstance(t, bool):
            self.last_t = float(t)
        if kind == Kind.PHASE:
            self.phase = phase_read(str(e.get("phase")))
        elif kind == Kind.BROWSER_CONNECTED:
            self.page = True
        elif kind == Kind.BROWSER_DETACHED:
            self.page = False
            if e.get("reason") == "disconnected":
                self.disconnects += 1
        elif kind == Kind.EPISODE_ABORTED:
            self.aborted += 1
        elif kind == Kind.EPISODE_END:
            self.episodes += 1
            self.last_outcome = e.get("outcome")
            self.fps = _number(e.get("fps"), self.fps)
            self.rtt_ms = _number(e.get("rtt_median_ms"), self.rtt_ms)
        elif kind == Kind.BROWSER_RTT:
            self.rtt_ms = _number(e.get("rtt_ms"), self.rtt_ms)
        elif kind == Kind.FINETUNE:
            self.finetunes += 1
            self.finetune_failed = False
            seconds = _number(e.get("seconds"), 0.0)
            self.last_finetune = f"{e.get('updates')} updates in {seconds:.1f} s"
        elif kind == Kind.ERROR:
            self.errors += 1
            self.last_error = str(e.get("message", ""))[:200]
            if e.get("where") == "finetune":
                self.finetune_failed = True


def _number(x: object, default):
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) else default


@dataclass(frozen=True)
class ParticipantStatus:
    """One row of the monitor."""

    participant_id: str
    phase: str
    live: bool  # a session runs in this process
    # In session, but let go from memory (a break with no page): rebuilt when their page comes
    # back, so "In session" until they end (or the break limit passes with no word from them).
    released: bool = False
    block: str = ""  # "Practice", "Block 1 of 2, copilot A"
    episode: str = ""  # "2 of 10" within the block, "" outside the game
    progress: str = ""  # "7 / 22" episodes of the whole session
    last_seen_s: float | None = None  # seconds since the page's last message
    page: bool = False
    rtt_ms: float | None = None
    fps: float | None = None
    disconnects: int = 0
    aborted: int = 0
    finetune: str = ""  # "running", "failed", the last one's figures, "" = none yet
    # BREAK: whether a start key would start the next episode ("ready") or what it waits for
    # ("copilot loading", "fine-tune running", "pause"); "" outside a live break.
    start: str = ""
    errors: int = 0
    last_error: str = ""
    failed: bool = False  # a worker job failed: the participant's page says the session stops
    last_outcome: str | None = None
    last_event_t: float | None = None
    # Which serving process holds the session (routes.process_name: "a2" is host a's second,
    # /s/a2/), "" in a single process's own monitor; set by the monitor of several
    # (web/monitor_remote.py), which also makes a row of each process it cannot read:
    # participant_id "" and what is wrong in ``problem``.
    process: str = ""
    problem: str = ""


def status_of(session: Session | None, pid: str, tally: LogTally, now: float) -> ParticipantStatus:
    """The row of one participant: their live session if any, else their log alone."""
    if session is None:
        return ParticipantStatus(
            pid, tally.phase or "new", live=False, page=False, rtt_ms=tally.rtt_ms,
            fps=tally.fps, disconnects=tally.disconnects, aborted=tally.aborted,
            finetune="failed" if tally.finetune_failed else tally.last_finetune,
            errors=tally.errors, last_error=tally.last_error, last_outcome=tally.last_outcome,
            last_event_t=tally.last_t,
        )  # fmt: skip
    v = session.view()
    block = v.block_title or ""
    if v.block_title and v.block_index:
        block += f", copilot {v.copilot_label}" if v.copilot_label else ", alone"
    rtt, fps = session.quality.latest()
    seen = session.last_seen()
    if v.training:
        finetune = "running"
    elif tally.finetune_failed:
        finetune = "failed"
    else:
        finetune = tally.last_finetune
    start = ""
    if v.phase == Phase.BREAK and not v.failed:
        if v.loading:
            start = "copilot loading"
        elif v.training:
            start = "fine-tune running"
        else:
            start = "ready" if v.can_start else "pause"
    return ParticipantStatus(
        participant_id=pid,
        phase=v.phase.value,
        live=v.phase not in FINISHED,
        block=block,
        episode=f"{v.episode} of {v.episodes_in_block}" if v.episodes_in_block else "",
        progress=f"{v.plan_episode} / {v.plan_episodes}" if v.plan_episode else "",
        last_seen_s=None if seen is None else max(0.0, now - seen),
        page=tally.page,
        rtt_ms=rtt if rtt is not None else tally.rtt_ms,
        fps=fps if fps is not None else tally.fps,
        disconnects=tally.disconnects,
        aborted=tally.aborted,
        finetune=finetune,
        start=start,
        errors=tally.errors,
        last_error=tally.last_error,
        failed=v.failed,
        last_outcome=v.last_outcome,
        last_event_t=tally.last_t,
    )


@dataclass
class _Seen:
    tail: EventTail
    tally: LogTally = field(default_factory=LogTally)
    last: ParticipantStatus | None = None


class StatusBoard:
    """The monitor's rows: every live session of ``registry``, then today's others.

    ``refresh`` reads the registry and the logs' new lines; call it from one thread (the
    monitor's ticker); ``active`` / ``today`` / ``session`` may be read from any thread."""

    def __init__(self, registry: SessionRegistry, *, scan_today: bool = True):
        self.registry = registry
        self._seen: dict[str, _Seen] = {}
        self._lock = threading.Lock()
        self._active: list[ParticipantStatus] = []
        self._today: list[ParticipantStatus] = []
        self._sessions: dict[str, Session] = {}
        if scan_today:
            self._scan_today()

    def _scan_today(self) -> None:
        """Participants whose log changed since local midnight (a restart keeps the day's list)."""
        midnight = _local_midnight(time.time())
        root = self.registry.store.root
        for log in sorted(root.glob("*/events.jsonl")):
            if not PID_RE.match(log.parent.name):
                continue
            try:
                if log.stat().st_mtime >= midnight:
                    self._entry(log.parent.name)
            except OSError:
                continue

    def _entry(self, pid: str) -> _Seen:
        seen = self._seen.get(pid)
        if seen is None:
            seen = self._seen[pid] = _Seen(EventTail(self.registry.store.dir(pid) / "events.jsonl"))
        return seen

    def refresh(self, now: float | None = None) -> tuple[list[ParticipantStatus], ...]:
        """Read what changed; returns (active, today), each sorted by participant id."""
        now = time.time() if now is None else now
        live = {s.participant_id: s for s in self.registry.live()}
        for pid in live:
            self._entry(pid)
        active, today = [], []
        midnight = _local_midnight(now)
        for pid, seen in sorted(self._seen.items()):
            events, restarted = seen.tail.read()
            if restarted:
                seen.tally = LogTally()
            for e in events:
                seen.tally.add(e)
            status = status_of(live.get(pid), pid, seen.tally, now)
            if pid not in live and seen.last is not None:
                # Gone from the registry: what it last showed, with the log's latest counts.
                status = replace(seen.last, live=False, phase=seen.tally.phase or seen.last.phase,
                                 page=False, last_seen_s=None, aborted=seen.tally.aborted,
                                 disconnects=seen.tally.disconnects, errors=seen.tally.errors,
                                 last_event_t=seen.tally.last_t)  # fmt: skip
            if pid not in live and self._in_session(seen.tally, now):
                status = replace(status, released=True)
            seen.last = status
            if status.live or status.released:
                active.append(status)
            elif seen.tally.phase is not None and (seen.tally.last_t or 0.0) >= midnight:
                # (a participant created and never started has no phase: not listed)
                today.append(status)
        with self._lock:
            self._active, self._today = active, today
            shown = {a.participant_id for a in active}
            self._sessions = {pid: s for pid, s in live.items() if pid in shown}
        return active, today

    def _in_session(self, tally: LogTally, now: float) -> bool:
        """A participant not in memory who has not ended: their log's last phase is not a
        finished one, and the break limit has not passed since its last line."""
        return (
            tally.phase is not None
            and tally.phase not in {p.value for p in FINISHED}
            and now - (tally.last_t or 0.0) <= self.registry.protocol.max_break_s
        )

    def active(self) -> list[ParticipantStatus]:
        with self._lock:
            return list(self._active)

    def today(self) -> list[ParticipantStatus]:
        with self._lock:
            return list(self._today)

    def session(self, pid: str) -> Session | None:
        """The live session of an active participant (None: not active)."""
        with self._lock:
            return self._sessions.get(pid)

    def knows(self, pid: str) -> bool:
        """Whether ``pid`` is a participant of this data folder (a watch link waits for them)."""
        return bool(PID_RE.fullmatch(pid)) and self.registry.store.dir(pid).is_dir()


def _local_midnight(t: float) -> float:
    lt = time.localtime(t)
    return time.mktime((lt.tm_year, lt.tm_mon, lt.tm_mday, 0, 0, 0, 0, 0, -1))
