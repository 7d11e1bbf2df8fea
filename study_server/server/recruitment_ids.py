"""``<data>/recruitment.json``: recruiting ID -> participant, the only place such an ID is kept.

A recruiting ID (Prolific's PROLIFIC_PID, a custom link's own) identifies a person on the platform,
so it is personal data: it never goes into a participant's folder, an event, a recording, an
export or a report. This one file of the data folder maps it to the pseudonymous participant
(``export --recruitment-ids OUT`` writes it out for payment; ``participant withdraw
--delete-data`` removes the participant's entry). Layout::

    {"format": 1,
     "studies": {"<protocol name>": {"<recruiting ID>": {"participant": "P003",
                                                         "params": {"STUDY_ID": "..."},
                                                         "cookie_sha256": "...",
                                                         "created": "2026-...Z"}}}}

The file is written before the open link's first participant is created, and each participant
created from the open link says so in its ``created`` event (``created_by``: ``OPEN_LINK``, the
platform and the study; never the ID). So the file missing while such a participant exists is
damage, not an empty study: ``read_ids`` raises ``RecruitmentFileMissing`` then, and the open
link (no arrival is given a second participant), ``verify`` and ``export --recruitment-ids``
all stop on it until the file is restored from a backup.

``cookie_sha256``: the hash of the secret cookie set in the browser of the ID's first arrival
(``open_link``: what resumes that participant through the open link, with their SESSION_ID).

Every change rewrites the file atomically (temp file, fsync, rename, fsync of the folder), and
callers hold the data folder's lock (``ParticipantStore.locked``) across look-up and change, so
two arrivals of one ID (two tabs, two servers) never make two participants.
"""

from __future__ import annotations

import json
import re
from datetime import UTC, datetime
from pathlib import Path

from study_server.event_log import Kind
from study_server.provenance import atomic_write_bytes
from study_server.server.participant_folder import EVENTS

RECRUITMENT_IDS = "recruitment.json"
FORMAT = 1
OPEN_LINK = "open link"  # the ``created_by.command`` of a participant the open link created


class RecruitmentFileUnreadable(ValueError):
    """``recruitment.json`` exists but cannot be read: no participant is created from the open
    link until it is restored (a new one could be a second participant for someone)."""


class RecruitmentFileMissing(RecruitmentFileUnreadable):
    """``recruitment.json`` is gone while participants came through the open link."""


def path_of(root: str | Path) -> Path:
    return Path(root) / RECRUITMENT_IDS


def created_by(platform: str, study: str) -> dict[str, str]:
    """What the ``created`` event of an open-link participant records (no recruiting ID)."""
    return {"command": OPEN_LINK, "platform": platform, "study": study}


def came_through_open_link(pdir: Path) -> bool:
    """Whether the participant folder's ``created`` event (its log's first line) says the open
    link created it."""
    try:
        with open(pdir / EVENTS, "rb") as f:
            first = json.loads(f.readline(1 << 16))
    except (OSError, ValueError):
        return False  # no log or a damaged one: verify names that on its own
    if not isinstance(first, dict) or first.get("type") != Kind.CREATED:
        return False
    by = first.get("created_by")
    return isinstance(by, dict) and by.get("command") == OPEN_LINK


def open_link_participants(root: str | Path) -> list[str]:
    """The participant folders under ``root`` that the open link created, by number."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if re.fullmatch(r"P\d{3,}", p.name) and p.is_dir()]
    found.sort(key=lambda p: int(p.name[1:]))
    return [p.name for p in found if came_through_open_link(p)]


def read_ids(root: str | Path) -> dict[str, dict[str, dict]]:
    """study -> recruiting ID -> entry; {} when there is no file yet (no participant came
    through the open link); ``RecruitmentFileMissing`` when it is gone while some did."""
    path = path_of(root)
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        came = open_link_participants(root)
        if came:
            many = f"{len(came)} participants" if len(came) > 3 else ", ".join(came)
            raise RecruitmentFileMissing(
                f"{path}: missing, while {many} came through the open link (each created event "
                "says so): restore it from a backup; until then the open link creates nobody"
            ) from None
        return {}
    except (OSError, ValueError) as e:
        raise RecruitmentFileUnreadable(f"{path}: unreadable ({e})") from None
    studies = data.get("studies") if isinstance(data, dict) else None
    if not isinstance(studies, dict) or data.get("format") != FORMAT:
        raise RecruitmentFileUnreadable(f"{path}: not a recruitment file of format {FORMAT}")
    for study, ids in studies.items():
        if not isinstance(ids, dict) or not all(
            isinstance(e, dict) and isinstance(e.get("participant"), str) for e in ids.values()
        ):
            raise RecruitmentFileUnreadable(f"{path}: study {study!r}: malformed entries")
    return studies


def ensure_file(root: str | Path) -> None:
    """Write an empty file if there is none (the caller has read it, or found no open-link
    participant, under the data folder's lock): from the first open-link participant on, the
    file's absence is damage."""
    if not path_of(root).exists():
        _write(root, {})


def _write(root: str | Path, studies: dict) -> None:
    text = json.dumps({"format": FORMAT, "studies": studies}, indent=2, sort_keys=True) + "\n"
    atomic_write_bytes(path_of(root), text.encode("utf-8"))


def lookup(root: str | Path, study: str, recruiting_id: str) -> str | None:
    """The participant id the recruiting ID arrived as, in ``study``; None: never seen."""
    entry = read_ids(root).get(study, {}).get(recruiting_id)
    return entry["participant"] if entry else None


def count(root: str | Path, study: str) -> int:
    """How many participants of ``study`` came through its open link."""
    return len(read_ids(root).get(study, {}))


def add(
    root: str | Path,
    study: str,
    recruiting_id: str,
    participant: str,
    params: dict[str, str],
    cookie_sha256: str = "",
) -> None:
    """Map ``recruiting_id`` to ``participant`` (the caller holds the data folder's lock);
    ``cookie_sha256``: the hash of the cookie set in the first arrival's browser."""
    studies = read_ids(root)
    entry = {
        "participant": participant,
        "params": dict(params),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    if cookie_sha256:
        entry["cookie_sha256"] = cookie_sha256
    studies.setdefault(study, {})[recruiting_id] = entry
    _write(root, studies)


def entry(root: str | Path, study: str, recruiting_id: str) -> dict | None:
    """The recruiting ID's entry in ``study`` (participant, params, ...); None: never seen."""
    return read_ids(root).get(study, {}).get(recruiting_id)


def forget(root: str | Path, participant: str) -> int:
    """Remove every entry of ``participant`` (a withdrawal deleting their data); how many.
    An unreadable file is left as it is (and says so: the caller reports it)."""
    if not path_of(root).exists():
        return 0
    studies = read_ids(root)
    removed = 0
    for ids in studies.values():
        for rid in [r for r, e in ids.items() if e["participant"] == participant]:
            del ids[rid]
            removed += 1
    if removed:
        _write(root, studies)
    return removed


def rows(root: str | Path) -> list[dict[str, str]]:
    """One row per recruiting ID: study, recruiting_id, participant, created, and the params."""
    out = []
    for study, ids in sorted(read_ids(root).items()):
        for rid, e in sorted(ids.items(), key=lambda kv: kv[1]["participant"]):
            params = e.get("params") if isinstance(e.get("params"), dict) else {}
            out.append(
                {
                    "study": study,
                    "recruiting_id": rid,
                    "participant": e["participant"],
                    "created": str(e.get("created", "")),
                    "params": ";".join(f"{k}={v}" for k, v in sorted(params.items())),
                }
            )
    return out
