"""A participant's ``events.jsonl``: the append-only, fsynced writer (``EventLog``) and the reader
that keeps what a torn or edited file still holds (``read_jsonl``). The kinds and fields of the
events are ``study_server/event_log.py``'s; the folder around the file is ``storage.py``'s."""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

from study_server.server import metrics
from study_server.writes import append_synced, dumps, fsync_dir

log = logging.getLogger(__name__)


def read_jsonl(path: str | Path) -> tuple[list[dict], list[str]]:
    """(records, warnings) of a JSON-lines file. A torn last line is skipped with a warning.

    A malformed line that is not the last one is also skipped and reported (it cannot come from
    our writer, which fsyncs whole lines; it means someone edited the file).
    """
    path = Path(path)
    if not path.exists():
        return [], []
    raw = path.read_bytes()
    lines = raw.split(b"\n")
    out: list[dict] = []
    warnings: list[str] = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        last = i == len(lines) - 1  # no trailing newline: the write was cut short
        try:
            obj = json.loads(line)
            if not isinstance(obj, dict):
                raise ValueError("not an object")
        except ValueError as e:
            what = "torn last line" if last else f"malformed line {i + 1}"
            warnings.append(f"{path}: {what} ignored ({len(line)} bytes): {e}")
            continue
        if last:
            # A complete JSON object but no newline: the newline was lost, the record was not.
            warnings.append(f"{path}: last line has no newline (kept)")
        out.append(obj)
    for w in warnings:
        log.warning(w)
    return out, warnings


class EventLog:
    """Append-only JSON-lines log; each ``append`` is one line written and fsynced.

    Thread-safe. ``seq`` continues from the last record on disk, so a resumed session keeps one
    gap-free numbering. If the file ends in a torn line (the process died mid-write), a newline
    is added first so the next record starts on its own line.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        records, self.warnings = read_jsonl(self.path)
        self._seq = max((int(r.get("seq", -1)) for r in records), default=-1) + 1
        new = not self.path.exists()
        # Held open for the session; unbuffered, so a refused write is never retried later.
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            if os.fstat(self._fd).st_size > 0:
                with open(self.path, "rb") as f:
                    f.seek(-1, os.SEEK_END)
                    if f.read(1) != b"\n":
                        append_synced(self._fd, b"\n", self.path)
            if new:
                fsync_dir(self.path.parent)
        except BaseException:
            self.close()
            raise

    def append(self, type: str, **fields: Any) -> dict:
        """Write ``{"t", "seq", "type", **fields}`` as one fsynced line and return it.

        ``WriteFailed`` when the disk refuses it: the log then ends where it did before."""
        with self._lock:
            if self._fd is None:
                raise ValueError(f"{self.path}: the log is closed")  # as a closed file says
            rec = {"t": time.time(), "seq": self._seq, "type": type, **fields}
            append_synced(self._fd, (dumps(rec) + "\n").encode("utf-8"), self.path)
            self._seq += 1
        metrics.event_written(type, fields)  # what is on disk, counted (server/metrics.py)
        return rec

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None


# ---------------------------------------------------------------- one participant's lock
