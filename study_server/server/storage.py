"""Participant data on disk: atomic writes, the append-only event log, participant records.

Layout (``docs/data-format.md`` has every field)::

    <root>/.lock                  fcntl lock held while a participant is created
    <root>/assignments.json       id -> order for every participant (a convenience copy)
    <root>/P001/participant.json  the ParticipantRecord (written first, before anything else)
    <root>/P001/protocol.toml     exact bytes of the protocol
    <root>/P001/events.jsonl      append-only, one JSON object per line, fsynced per line
    <root>/P001/.session.lock     fcntl lock held by the participant's live Session
    <root>/P001/withdrawn.json    present once the participant is withdrawn (``withdraw``)

One bad folder never takes the others down: a participant whose ``participant.json`` cannot be
read (or is gone from a folder holding data) is a ``FolderProblem`` (one line: folder, file,
problem) and is left out of listing, export, assignment and serving; everyone else goes on. A
folder whose event log is missing or empty while it holds recordings is refused a session
(``check_event_log``): starting that participant at consent again would overwrite them.

Crash safety: every whole-file write goes to a temp file in the same directory, is fsynced,
renamed over the target and the directory is fsynced, so a reader sees the old or the new file,
never half of one. The event log is only ever appended to, one fsynced line at a time; a torn
last line (power loss mid-write) is ignored by the reader and reported. A write the disk refuses
raises ``writes.WriteFailed`` (one line) and leaves the previous file, or the log as it ended.
"""

from __future__ import annotations

import contextlib
import fcntl
import hmac
import json
import logging
import secrets
import shutil
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

from study_server.event_log import Kind, phase_read
from study_server.platform.marks import marked_status
from study_server.provenance import code_version
from study_server.server import recruitment_ids
from study_server.server.assignment import (  # imported from here too
    NOT_IN_PROGRESS,
    choose_comparison_reversed,
    choose_order,
)
from study_server.server.event_file import EventLog, read_jsonl  # imported from here too
from study_server.server.participant_folder import (  # imported from here too
    EVENTS,
    PARTICIPANT_DATA,
    RECORD,
    WITHDRAWN,
    FolderProblem,
    RecordUnreadable,
    SessionLock,
    event_log_problem,
)
from study_server.server.participant_record import (  # imported from here too
    PID_RE,
    ParticipantRecord,
    hash_token,
    participant_seeds,
    texts_sha256,
)
from study_server.server.protocol import Protocol
from study_server.serving.shard import next_number
from study_server.writes import (  # atomic_write_json, dumps: imported from here too
    atomic_write_bytes,
    atomic_write_json,
    fsync_dir,
)

log = logging.getLogger(__name__)

# "returned", "timed_out": the recruiting platform ended them (platform/marks.py).


# ---------------------------------------------------------------- participants


def status_from_events(events: list[dict]) -> str:
    """ "new" (only created), the last phase entered ("consent" ... "done"), or "withdrawn"."""
    status = "new"
    for e in events:
        if e.get("type") == Kind.PHASE and isinstance(e.get("phase"), str):
            status = phase_read(e["phase"])  # an older log's "debrief" is "done"
        elif e.get("type") == Kind.WITHDRAWN:
            return "withdrawn"
    return status


def read_withdrawal(pdir: str | Path) -> dict | None:
    """The participant's ``withdrawn.json`` if there is one (``ParticipantStore.withdraw``)."""
    path = Path(pdir) / WITHDRAWN
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except ValueError:  # not from our atomic writer; its presence still means withdrawn
        log.warning("%s: unreadable; the participant counts as withdrawn", path)
        return {"participant": Path(pdir).name, "reason": "", "unreadable": True}


def participant_status(pdir: str | Path, events: list[dict]) -> str:
    """ "withdrawn" once ``withdrawn.json`` exists, else "returned" / "timed_out" once the
    platform ended them (``platform.json``, even after they finished: a returned submission is
    not to be used), else ``status_from_events(events)``."""
    if read_withdrawal(pdir) is not None:
        return "withdrawn"
    return marked_status(pdir) or status_from_events(events)


class ParticipantStore:
    """All participants under ``root`` (e.g. ``participants/``)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self._told: set[str] = set()  # problems already shown (problems()) or logged
        self._held = threading.local()  # this thread's depth in locked()
        # by_token's last scan and the stat of every record it read: a code (a wrong one
        # included) costs a listing and a stat per participant, not a parse of every record.
        self._scanned: tuple[tuple, list[ParticipantRecord], list[FolderProblem]] | None = None
        self._scan_lock = threading.Lock()
        self.record_reads = 0  # participant.json files parsed (load), for the tests and bench

    def dir(self, pid: str) -> Path:
        if not PID_RE.match(pid):
            raise ValueError(f"not a participant id: {pid!r}")
        return self.root / pid

    @contextlib.contextmanager
    def locked(self):
        """The data folder's lock (``.lock``): across threads and processes; re-entrant within
        a thread (the open link looks an ID up and creates its participant under one lock)."""
        # fcntl locks are per open file description and released when the process dies, so a
        # killed `participant new` can never leave the store locked.
        if getattr(self._held, "depth", 0):
            self._held.depth += 1
            try:
                yield
            finally:
                self._held.depth -= 1
            return
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / ".lock", "a+") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            self._held.depth = 1
            try:
                yield
            finally:
                self._held.depth = 0
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    _locked = locked

    def _numbers(self) -> list[int]:
        if not self.root.exists():
            return []
        return sorted(int(m.group(1)) for p in self.root.iterdir() if (m := PID_RE.match(p.name)))

    def create(
        self, protocol: Protocol, created_by: dict | None = None
    ) -> tuple[ParticipantRecord, str]:
        """A new participant with its order assigned; returns (record, secret token).

        The token is shown once (in the link) and only its sha256 is stored. ``created_by``: who
        made it, when not ``participant new`` (``bot`` writes its pilot and seed, to find its
        own participants again); recorded in the ``created`` event.
        """
        with self._locked():
            numbers = self._numbers()
            # A host's shard numbers in its own block (serving/shard.py): IDs never collide.
            number = next_number(self.root, numbers)
            pid = f"P{number:03d}"
            mine = [r for r in self.list() if r.protocol_name == protocol.name]
            now = time.time()
            statuses = {r.id: self.assignment_status(r.id, protocol, now) for r in mine}
            order = choose_order(protocol, number, [(r.order, statuses[r.id]) for r in mine])
            reversed_ = choose_comparison_reversed(
                protocol,
                number,
                order,
                [(r.order, r.comparison_reversed, statuses[r.id]) for r in mine],
            )
            token = secrets.token_urlsafe(16)
            record = ParticipantRecord(
                id=pid,
                token_sha256=hash_token(token),
                order=order,
                # Labels follow block position: the first copilot met is "A", the second "B".
                labels={c: protocol.labels[i] for i, c in enumerate(order)},
                seeds=participant_seeds(protocol.seed, number),
                protocol_sha256=protocol.sha256,
                protocol_name=protocol.name,
                code_version=code_version(),
                created=datetime.now(UTC).isoformat(timespec="seconds"),
                comparison_reversed=reversed_,
                texts_sha256=texts_sha256(protocol),
            )
            pdir = self.root / pid
            pdir.mkdir()
            fsync_dir(self.root)
            # The order is on disk before anything else about this participant exists.
            atomic_write_json(pdir / RECORD, record.to_json())
            self._write_assignments()
            atomic_write_bytes(pdir / "protocol.toml", protocol.text.encode("utf-8"))
            events = EventLog(pdir / EVENTS)
            events.append(
                "created",
                participant=pid,
                order=list(order),
                labels=record.labels,
                comparison_reversed=reversed_,
                protocol_sha256=protocol.sha256,
                protocol_name=protocol.name,
                code_version=record.code_version,
                **({"created_by": created_by} if created_by is not None else {}),
            )
            events.close()
            return record, token

    def _write_assignments(self) -> None:
        records, problems = self.scan()
        data = {
            r.id: {
                "order": list(r.order),
                "comparison_reversed": r.comparison_reversed,
                "protocol_name": r.protocol_name,
                "created": r.created,
            }
            for r in records
        }
        # A participant whose record cannot be read keeps its previous entry: this copy is then
        # the only place its order is still written down.
        path = self.root / "assignments.json"
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            old = {}
        if isinstance(old, dict):
            data.update({p.folder: old[p.folder] for p in problems if p.folder in old})
        atomic_write_json(path, dict(sorted(data.items(), key=lambda kv: int(kv[0][1:]))))

    def load(self, pid: str) -> ParticipantRecord | None:
        """The participant's record; None when the folder has no ``participant.json``. Raises
        ``RecordUnreadable`` (a ValueError) when the file is there but is not a valid record."""
        path = self.dir(pid) / RECORD
        if not path.is_file():
            return None
        self.record_reads += 1
        try:
            rec = ParticipantRecord.from_json(json.loads(path.read_bytes()))
        except ValueError as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
            raise RecordUnreadable(f"unreadable ({e})") from None
        if rec.id != pid:
            raise RecordUnreadable(f"says it is {rec.id}, in folder {pid}")
        return rec

    def scan(self) -> tuple[list[ParticipantRecord], list[FolderProblem]]:
        """(every readable participant by number, a ``FolderProblem`` per folder left out).

        Left out: a ``participant.json`` that cannot be read, or one missing from a folder that
        holds data. A folder without participant.json and without data (a creation killed
        between mkdir and the first write) is skipped without a word; its number is never
        reused.
        """
        records: list[ParticipantRecord] = []
        problems: list[FolderProblem] = []
        for n in self._numbers():
            pid = f"P{n:03d}"
            pdir = self.root / pid
            if not pdir.is_dir():
                problems.append(FolderProblem(pid, "", "not a folder"))
                continue
            try:
                rec = self.load(pid)
            except RecordUnreadable as e:
                problems.append(FolderProblem(pid, RECORD, f"{e}; left out until it is restored"))
                continue
            if rec is None:
                data = sorted(p.name for p in pdir.iterdir() if not p.name.startswith("."))
                if data:
                    problems.append(
                        FolderProblem(
                            pid, RECORD, f"missing (the folder holds {', '.join(data)}); left out"
                        )
                    )
                continue
            records.append(rec)
        return records, problems

    def list(self) -> list[ParticipantRecord]:
        """Every participant whose record can be read, by number (``scan`` says who is not)."""
        return self.scan()[0]

    def problems(self) -> list[FolderProblem]:
        """Every folder left out (``scan``) and every participant refused a session because
        their event log is gone while their recordings are not (``event_log_problem``)."""
        records, problems = self.scan()
        for rec in records:
            if self.withdrawal(rec.id) is not None:
                continue  # never served again: nothing can be overwritten
            problem = event_log_problem(self.dir(rec.id))
            if problem is not None:
                problems.append(problem)
        self._told.update(str(p) for p in problems)  # the caller shows them
        return sorted(problems, key=lambda p: int(p.folder[1:]))

    def by_token(self, token: str) -> ParticipantRecord | None:
        """The participant whose link carries ``token``; None for an unknown token."""
        if not token:
            return None
        digest = hash_token(token)
        records, problems = self._scan_if_changed()
        for p in problems:  # the server's log names each folder left out, once
            if str(p) not in self._told:
                self._told.add(str(p))
                log.warning("%s: %s", self.root, p)
        for rec in records:
            if hmac.compare_digest(rec.token_sha256, digest):
                return rec
        return None

    def _scan_if_changed(self) -> tuple[list[ParticipantRecord], list[FolderProblem]]:
        """``scan``, again only when a folder or a record changed since the last one (its
        stamp: every participant folder's name and its record's inode, size and mtime)."""
        stamp = []
        for n in self._numbers():
            path = self.root / f"P{n:03d}" / RECORD
            try:
                st = path.stat()
                stamp.append((n, st.st_ino, st.st_size, st.st_mtime_ns))
            except OSError:  # no record (yet, or any more): scan says what that means
                stamp.append((n, None, None, None))
        key = tuple(stamp)
        with self._scan_lock:
            if self._scanned is not None and self._scanned[0] == key:
                return self._scanned[1], self._scanned[2]
        records, problems = self.scan()
        with self._scan_lock:
            self._scanned = (key, records, problems)
        return records, problems

    def events(self, pid: str) -> list[dict]:
        return read_jsonl(self.dir(pid) / EVENTS)[0]

    def status(self, pid: str) -> str:
        """ "withdrawn", or derived from events.jsonl: "new", "consent", ..., "done"."""
        return participant_status(self.dir(pid), self.events(pid))

    def assignment_status(self, pid: str, protocol: Protocol, now: float | None = None) -> str:
        """``status``, or "idle" for an unfinished participant away past ``protocol``'s limits
        (``idle.idle_past_limits``): what balanced assignment counts them as."""
        events = self.events(pid)
        status = participant_status(self.dir(pid), events)
        # Here, not at the top: idle reads the log through session/, which imports this module.
        from study_server.server.idle import idle_past_limits

        if status not in NOT_IN_PROGRESS and idle_past_limits(events, protocol, now):
            return "idle"
        return status

    def withdrawal(self, pid: str) -> dict | None:
        """The content of ``withdrawn.json`` (None: not withdrawn)."""
        return read_withdrawal(self.dir(pid))

    def withdraw(
        self, pid: str, reason: str = "", delete_data: bool = False, wait_s: float = 30.0
    ) -> dict:
        """Mark ``pid`` withdrawn (``withdrawn.json``, atomic); with ``delete_data`` also remove
        its recorded data. Returns the marker.

        The marker is a file of its own, not a line in events.jsonl, so it can be written while a
        server is recording the participant: a live session sees it within a second (or when
        the episode being played ends), records its ``withdrawn`` event, ends and lets go of the
        participant. Deleting waits up to ``wait_s`` for that, then raises ``ParticipantBusy``
        (the participant stays withdrawn; run it again to delete). Withdrawing again only adds
        the deletion.
        """
        pdir = self.dir(pid)
        # A record that cannot be read still names a participant who may be withdrawn.
        if not (pdir / RECORD).is_file():
            raise ValueError(f"no participant {pid} in {self.root}")
        marker = self.withdrawal(pid) or {
            "participant": pid,
            "withdrawn": datetime.now(UTC).isoformat(timespec="seconds"),
            "reason": reason,
            "data_deleted": [],
        }
        if reason and not marker.get("reason"):
            marker["reason"] = reason
        # The marker goes first: it tells a live session to stop, and a crash while deleting
        # leaves a withdrawn participant, never one whose data is half gone without a word.
        atomic_write_json(pdir / WITHDRAWN, marker)
        if not delete_data:
            return marker
        lock = SessionLock(pdir, wait_s=wait_s)
        try:
            deleted = []
            for name in PARTICIPANT_DATA:
                path = pdir / name
                if path.is_dir():
                    shutil.rmtree(path)
                elif path.exists():
                    path.unlink()
                else:
                    continue
                deleted.append(name)
            with self.locked():  # the recruiting ID goes too (it is personal data)
                if recruitment_ids.forget(self.root, pid):
                    deleted.append(recruitment_ids.RECRUITMENT_IDS)
            marker["data_deleted"] = sorted({*marker.get("data_deleted", []), *deleted})
            marker["data_deleted_at"] = datetime.now(UTC).isoformat(timespec="seconds")
            atomic_write_json(pdir / WITHDRAWN, marker)
            fsync_dir(pdir)
        finally:
            lock.release()
        return marker
