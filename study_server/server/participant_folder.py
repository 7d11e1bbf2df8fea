"""One participant's folder: the names of its files, what may be built inside it, the lock a live
session holds on it, and the problems that keep a session from being built for it (a folder whose
event log is gone while it holds recordings, a withdrawn, abandoned or screened-out participant).
"""

from __future__ import annotations

import fcntl
import time
from dataclasses import dataclass
from pathlib import Path

from study_server.server.event_file import read_jsonl
from study_server.writes import failed

EVENTS = "events.jsonl"
RECORD = "participant.json"
WITHDRAWN = "withdrawn.json"
SESSION_LOCK = ".session.lock"
# What a withdrawal with data deletion removes; participant.json (the order, for counterbalancing)
# and withdrawn.json (when, why, what was deleted) stay: neither says anything about the person.
PARTICIPANT_DATA = (EVENTS, "session.rrd", "survey.json", "rrd", "transitions", "checkpoints")


class OutsideFolder(ValueError):
    """A path built from names (a condition, an episode key) would leave the participant folder."""


def inside(pdir: str | Path, rel: str | Path) -> Path:
    """``pdir / rel``, refused unless it stays inside ``pdir``: names that build paths come from
    files (protocols, logs) and must never write elsewhere."""
    root = Path(pdir).resolve()
    path = (root / rel).resolve()
    if not path.is_relative_to(root) or path == root:
        raise OutsideFolder(f"{rel}: not inside the participant folder {pdir}")
    return Path(pdir) / rel


class ParticipantBusy(RuntimeError):
    """Another live session (this process or another server) holds the participant."""


class ParticipantWithdrawn(RuntimeError):
    """The participant is withdrawn: no session is built for them again."""


class ParticipantAbandoned(RuntimeError):
    """The participant's session ended as abandoned (idle past a protocol limit): no session is
    built for them again."""


class ParticipantTimedOut(ParticipantAbandoned):
    """The participant's session ended as timed out (past the protocol's ``max_session_s``): no
    session is built for them again."""


class ParticipantScreenedOut(RuntimeError):
    """The device check screened the participant out: no session is built for them again."""


class EventLogMissing(RuntimeError):
    """The participant's event log is missing or empty but their folder holds recordings: no
    session is built (it would start at consent and overwrite them) until the experimenter acts."""


class RecordUnreadable(ValueError):
    """``participant.json`` exists but is not a valid participant record."""


@dataclass(frozen=True)
class FolderProblem:
    """One thing wrong in the participants' folder, printed as one line: folder, file, problem."""

    folder: str  # "P003" ("" for a file of the data folder itself)
    file: str  # "participant.json", "events.jsonl", ... ("" for the folder itself)
    problem: str

    def __str__(self) -> str:
        where = "/".join(part for part in (self.folder, self.file) if part)
        return f"{where}: {self.problem}"


class SessionLock:
    """An exclusive ``flock`` on ``<participant>/.session.lock`` while a Session is live.

    Two servers on one data folder can then never both record the same participant, and a
    withdrawal that deletes data knows no server is writing it. The OS drops the lock when the
    holder dies, so a crash never leaves a participant locked.
    """

    def __init__(self, pdir: str | Path, wait_s: float = 0.0):
        self.path = Path(pdir) / SESSION_LOCK
        try:  # a read-only or full disk: the one-line WriteFailed every refused write raises
            self._f = open(self.path, "a+")  # noqa: SIM115 (held for the session's life)
        except OSError as e:
            raise failed(self.path, e) from e
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(self._f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    break
                time.sleep(0.05)
        self._f.close()
        raise ParticipantBusy(f"{Path(pdir).name} is being recorded by a live session")

    def release(self) -> None:
        if not self._f.closed:
            fcntl.flock(self._f.fileno(), fcntl.LOCK_UN)
            self._f.close()


def recorded_data(pdir: str | Path) -> list[str]:
    """The names of ``PARTICIPANT_DATA`` other than the log that hold something in ``pdir``."""
    out = []
    for name in PARTICIPANT_DATA[1:]:
        path = Path(pdir) / name
        if (path.is_dir() and any(path.iterdir())) or (path.is_file() and path.stat().st_size):
            out.append(name)
    return out


def event_log_problem(pdir: str | Path, events: list[dict] | None = None) -> FolderProblem | None:
    """The problem when ``pdir``'s event log is missing or holds no event while the folder holds
    recordings (``recorded_data``); None otherwise. ``events``: the log, if already read.

    Such a participant would look new, start at consent and overwrite their recordings,
    transitions and checkpoints, so no session is built for them (``check_event_log``).
    """
    pdir = Path(pdir)
    path = pdir / EVENTS
    if events is None:
        events = read_jsonl(path)[0] if path.is_file() else []
    if events:
        return None
    data = recorded_data(pdir)
    if not data:
        return None
    if not path.exists():
        state = "missing"
    elif path.stat().st_size == 0:
        state = "empty"
    else:
        state = "holds no readable event"
    return FolderProblem(
        pdir.name,
        EVENTS,
        f"{state}, but the folder holds {', '.join(data)}: their link is refused (a restart at "
        f"consent would overwrite those) until {EVENTS} is restored from a backup, they are "
        f"withdrawn (participant withdraw --id {pdir.name} [--delete-data]) or those files are "
        "moved out of the folder to start over",
    )


def check_event_log(pdir: str | Path) -> None:
    """Raise ``EventLogMissing`` when ``event_log_problem`` finds one; called before a Session
    is built for the participant."""
    problem = event_log_problem(pdir)
    if problem is not None:
        raise EventLogMissing(str(problem))
