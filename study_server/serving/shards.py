"""Several hosts' data folders read as one study: ``export``, ``analyze``, ``verify`` and
``participant list`` take ``--data a/ b/ ...`` (docs/deployment.md, "The hosts' data on the
analyst's machine").

Each host of a study served from several machines keeps its own shard (``serve --host-id``,
serving/shard.py), numbering its participants in a block of its own, so the folders brought
together hold each participant ID once. A folder given twice, a shard copied into two places,
or two hosts that served without ``--host-id`` each numbering from P001 would count someone
twice, or two people as one: an ID found in two folders is refused, naming both, before
anything is read or written.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from study_server.server.storage import PID_RE

HELP = (
    "Folder holding the participants' data; several (--data a/ b/) for a study served from "
    "several hosts: their shards, read as one (an ID in two of them is refused)."
)


class ShardCollision(ValueError):
    """The same participant ID in two of the folders given."""


def as_folders(data: Path | str | Iterable[Path | str]) -> tuple[Path, ...]:
    """``data`` (one folder or several) as a tuple of paths."""
    if isinstance(data, str | Path):
        return (Path(data),)
    return tuple(Path(d) for d in data)


def participant_folders(data: Path | str | Iterable[Path | str]) -> list[Path]:
    """Every ``P<digits>`` folder in the folders ``data``, by number; ``ShardCollision`` naming
    the first ID found in two of them."""
    seen: dict[str, Path] = {}
    for root in as_folders(data):
        if not root.is_dir():
            continue
        mine = [p for p in root.iterdir() if PID_RE.match(p.name) and p.is_dir()]
        for pdir in sorted(mine, key=lambda p: int(p.name[1:])):
            other = seen.get(pdir.name)
            if other is not None:
                same = other.parent.resolve() == root.resolve()
                raise ShardCollision(
                    f"{pdir.name} is in both {other.parent} and {root}: "
                    + (
                        "the same folder given twice"
                        if same
                        else "two folders holding the same participant ID (a shard copied "
                        "twice, or hosts that served without --host-id); give each host's "
                        "shard once"
                    )
                )
            seen[pdir.name] = pdir
    return sorted(seen.values(), key=lambda p: int(p.name[1:]))


def check_folders(data: Path | str | Iterable[Path | str]) -> tuple[Path, ...]:
    """The folders, once none is missing and no ID is in two of them; else SystemExit with the
    one-line reason (the commands' check before reading)."""
    folders = as_folders(data)
    if not folders:
        raise SystemExit("error: --data: name at least one folder")
    for root in folders:
        if not root.is_dir():
            raise SystemExit(f"error: {root}: no such folder")
    try:
        participant_folders(folders)
    except ShardCollision as e:
        raise SystemExit(f"error: {e}") from None
    return folders


def shown(folders: Iterable[Path]) -> str:
    """The folders for a line of output: ``a``, or ``a, b``."""
    return ", ".join(str(f) for f in folders)
