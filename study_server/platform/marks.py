"""``<participant>/platform.json``: the platform's last word on a participant, when it ended them.

``study-server prolific`` writes it when the platform reports a submission as returned (the
participant gave it back) or timed out (they took longer than the platform's maximum time)::

    {"status": "returned", "submission_status": "RETURNED", "marked": "2026-...Z"}

Such a participant counts as neither finished nor in progress (``storage.NOT_IN_PROGRESS``):
balanced assignment is left to those who stay, and the analysis leaves them out. The file holds
no recruiting ID (those stay in ``recruitment.json``). It is a file of its own, like
``withdrawn.json``, so it can be written while a server records the participant.
"""

from __future__ import annotations

import json
import logging
from datetime import UTC, datetime
from pathlib import Path

from study_server.writes import atomic_write_bytes

log = logging.getLogger(__name__)

PLATFORM_MARK = "platform.json"
# Participant status <- the platform's submission status that ends them.
MARKED = {"returned": "RETURNED", "timed_out": "TIMED-OUT"}


def read_mark(pdir: str | Path) -> dict | None:
    """The participant's ``platform.json``; None when there is none (or it is unreadable, which
    is logged: the participant then keeps the status their log gives)."""
    path = Path(pdir) / PLATFORM_MARK
    try:
        mark = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        log.warning("%s: unreadable (%s); the platform's status is not applied", path, e)
        return None
    if not isinstance(mark, dict) or mark.get("status") not in MARKED:
        log.warning("%s: not a platform mark; ignored", path)
        return None
    return mark


def marked_status(pdir: str | Path) -> str | None:
    """``"returned"`` or ``"timed_out"`` when the platform ended the participant, else None."""
    mark = read_mark(pdir)
    return None if mark is None else mark["status"]


def write_mark(pdir: str | Path, status: str) -> dict:
    """Record that the platform ended the participant as ``status`` (atomic); returns the mark.
    The first mark stays: a participant returned once is not re-marked by a later sync."""
    if status not in MARKED:
        raise ValueError(f"not a platform status: {status!r}")
    old = read_mark(pdir)
    if old is not None:
        return old
    mark = {
        "status": status,
        "submission_status": MARKED[status],
        "marked": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    text = json.dumps(mark, indent=2, sort_keys=True) + "\n"
    atomic_write_bytes(Path(pdir) / PLATFORM_MARK, text.encode("utf-8"))
    return mark
