"""The append-only audit file (``<data>/platform_audit.jsonl``): every platform call of every
``--apply`` run, written before it is sent, and its answer, written when it comes.

One JSON object per line, appended and fsynced one line at a time (``writes.append_synced``), so
a run killed at any moment leaves every call it sent on disk, the last one perhaps without its
answer. Lines::

    {"t": UTC, "run": id, "kind": "run", "study": ..., "protocol": ..., "api": URL}
    {"t": UTC, "run": id, "kind": "call", "call": n, "what": "approve", "participant": "P001",
     "submission": ..., "method": "POST", "path": ..., "body": {...}, "rows": [...]}
    {"t": UTC, "run": id, "kind": "answer", "call": n, "status": 200, "body": ...}
    {"t": UTC, "run": id, "kind": "answer", "call": n, "status": null, "error": "..."}
    {"t": UTC, "run": id, "kind": "mark", "participant": "P003", "submission": ..., "status": ...}
    {"t": UTC, "run": id, "kind": "end", "result": "complete" | "stopped: ..."}

``rows`` (bonus calls only): participant, submission, cents and the rule's inputs. Submission
IDs are the platform's, so the file is personal data like ``recruitment.json``: it stays in the
data folder. It never holds the API token. ``Ledger`` reads it back: what a later run must not
do again.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from study_server.writes import append_synced, failed

AUDIT_FILE = "platform_audit.jsonl"


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


class AuditFile:
    """One run's writer: appends to ``path`` (created 600: it names the platform's IDs)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.run = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ-") + secrets.token_hex(3)
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
        except OSError as e:
            raise failed(self.path, e) from None
        self._calls = 0

    def _append(self, kind: str, **fields: Any) -> dict:
        line = {"t": _now(), "run": self.run, "kind": kind, **fields}
        append_synced(self._fd, (json.dumps(line, sort_keys=True) + "\n").encode(), self.path)
        return line

    def start(self, **fields: Any) -> None:
        self._append("run", **fields)

    def call(self, what: str, method: str, path: str, body: Any, **who: Any) -> int:
        """Record a call about to be sent; returns its number (for ``answer``)."""
        self._calls += 1
        self._append(
            "call", call=self._calls, what=what, method=method, path=path, body=body, **who
        )
        return self._calls

    def answer(self, call: int, status: int | None, body: Any = None, error: str = "") -> None:
        fields: dict[str, Any] = {"call": call, "status": status, "body": body}
        if error:
            fields["error"] = error
        self._append("answer", **fields)

    def mark(self, participant: str, submission: str, status: str) -> None:
        self._append("mark", participant=participant, submission=submission, status=status)

    def end(self, result: str) -> None:
        self._append("end", result=result)

    def close(self) -> None:
        os.close(self._fd)


def read_lines(path: Path) -> list[dict]:
    """Every whole line of the audit file ([] when there is none; a torn last line is skipped)."""
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        return []
    out = []
    for text in raw.splitlines():
        try:
            line = json.loads(text)
        except ValueError:
            continue
        if isinstance(line, dict):
            out.append(line)
    return out


@dataclass
class Ledger:
    """What earlier runs did, from the audit file: by submission ID."""

    approved: set[str] = field(default_factory=set)
    """Approvals the platform answered with success."""
    returns_requested: set[str] = field(default_factory=set)
    screened_out: set[str] = field(default_factory=set)
    paid: set[str] = field(default_factory=set)
    """Bonuses in a pay call the platform answered with success."""
    pay_unknown: dict[str, str] = field(default_factory=dict)
    """Bonuses in a pay call sent without a success answer and without a refusal (the run was
    killed, the connection failed, the platform answered 5xx): they may have been paid, so they
    are never paid again by this command. Submission -> why."""

    @classmethod
    def read(cls, path: Path) -> Ledger:
        lines = read_lines(path)
        answers = {(ln["run"], ln["call"]): ln for ln in lines if ln.get("kind") == "answer"}
        ledger = cls()
        for ln in lines:
            if ln.get("kind") != "call":
                continue
            ans = answers.get((ln.get("run"), ln.get("call")))
            status = ans.get("status") if ans else None
            ok = isinstance(status, int) and 200 <= status < 300
            refused = isinstance(status, int) and 400 <= status < 500  # not done (429 included)
            what, sid = ln.get("what"), ln.get("submission", "")
            if what == "approve" and ok:
                ledger.approved.add(sid)
            elif what == "request_return" and ok:
                ledger.returns_requested.add(sid)
            elif what == "screen_out" and ok:
                ledger.screened_out.add(sid)
            elif what == "bonus_pay":
                for row in ln.get("rows") or []:
                    if ok:
                        ledger.paid.add(row["submission"])
                        ledger.pay_unknown.pop(row["submission"], None)
                    elif not refused and row["submission"] not in ledger.paid:
                        why = "no answer recorded" if ans is None else f"answer {status}"
                        why = f"pay call of run {ln['run']}: {why}"
                        ledger.pay_unknown[row["submission"]] = why
        return ledger
