"""How many participants the open link may create now: limits that hold for the whole study.

A process's own memory would not do: with ``serve --workers 2`` (or two hosts on one data
folder) each process counted only its own creations, so the per-minute limit doubled, and one
address sending fake recruiting IDs kept every genuine newcomer at "try again shortly". So the
open link's recent creations are kept in the data folder, ``<data>/.open_link_recent.json``,
read and written under the folder's lock (``ParticipantStore.locked``, which ``OpenLink.arrive``
holds across look-up, check and creation), by every process serving the study:

    {"format": 1, "created": [{"study": "smoke", "t": 1798170000.5, "by": "3f1c..."}, ...]}

``t`` is wall-clock time (shared by the processes of one machine and, roughly, by hosts), ``by``
the first 16 hex digits of the sha256 of the client's address (``None``: not limited by address,
e.g. this machine's own pages). Only the last ``WINDOW_S`` are kept: an address is not stored
for longer, and a hash of an IPv4 address is not anonymous (all of them can be tried), so the
file is pruned at every creation. Limits (``CreationLimits``):

- ``per_minute`` creations in any minute for the study (``serve --open-link-per-minute``);
- ``per_address`` creations in any hour from one address (``serve --open-link-per-address``),
  so one source cannot starve the rest;
- ``max_participants`` in all (``serve --open-link-max``), counted in ``recruitment.json``.

A damaged or unreadable file counts as no recent creation (one log line): it only holds rates.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

from study_server.writes import atomic_write_json

log = logging.getLogger(__name__)

RECENT = ".open_link_recent.json"
FORMAT = 1
WINDOW_S = 3600.0  # the per-address window, and how long an entry is kept


@dataclass(frozen=True)
class CreationLimits:
    """The open link's creation limits for one study, across every process serving it."""

    per_minute: int = 20
    """New participants in any minute (``serve --open-link-per-minute``)."""
    per_address: int = 5
    """New participants in any hour from one client address (``serve --open-link-per-address``;
    behind the TLS proxy, the X-Forwarded-For address: ``serving/proxy.py``)."""
    max_participants: int = 1000
    """New participants in all (``serve --open-link-max``)."""


def address_key(address: str | None) -> str | None:
    """What the file keeps of ``address`` (None: not limited by address)."""
    if address is None:
        return None
    return hashlib.sha256(address.encode("utf-8")).hexdigest()[:16]


def _read(root: Path) -> list[dict]:
    path = root / RECENT
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        created = data["created"]
        return [e for e in created if isinstance(e, dict) and isinstance(e.get("t"), int | float)]
    except FileNotFoundError:
        return []
    except (OSError, ValueError, TypeError, KeyError) as e:
        log.warning("open link: %s unreadable (%s): counted as no recent creation", path, e)
        return []


def refusal(
    root: str | Path, study: str, address: str | None, limits: CreationLimits, now: float
) -> tuple[str, str] | None:
    """Why the study may not create a participant for ``address`` now, as (the arrival's kind,
    one log line without the address), or None. Call under the data folder's lock."""
    recent = [e for e in _read(Path(root)) if e.get("study") == study and now - e["t"] < WINDOW_S]
    minute = sum(1 for e in recent if now - e["t"] < 60.0)
    if minute >= limits.per_minute:
        return "busy", (
            f"{minute} created in the last minute, the limit is {limits.per_minute} "
            "(serve --open-link-per-minute)"
        )
    key = address_key(address)
    if key is not None:
        mine = sum(1 for e in recent if e.get("by") == key)
        if mine >= limits.per_address:
            return "busy", (
                f"{mine} created from this address in the last hour, the limit is "
                f"{limits.per_address} (serve --open-link-per-address)"
            )
    return None


def note_created(root: str | Path, study: str, address: str | None, now: float) -> None:
    """Count a creation for ``address`` (under the data folder's lock, with ``refusal``);
    entries older than ``WINDOW_S`` go."""
    root = Path(root)
    kept = [e for e in _read(root) if now - e["t"] < WINDOW_S]
    kept.append({"study": study, "t": round(now, 3), "by": address_key(address)})
    atomic_write_json(root / RECENT, {"format": FORMAT, "created": kept})
