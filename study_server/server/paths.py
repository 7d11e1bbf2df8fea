"""Path containment: files the server writes or reads for a participant stay in their folder.

Names that end up in paths (condition names, episode keys, the relative paths recorded in
``events.jsonl``) come from files someone may have edited; ``inside`` turns such a name into a
path and refuses one that would leave the folder (``..``, an absolute path, a symlink out).
"""

from __future__ import annotations

import os
from pathlib import Path


class OutsideFolder(ValueError):
    """A path built from a name would leave the folder it must stay in."""


def within(path: str | os.PathLike, folder: str | os.PathLike) -> bool:
    """Whether ``path`` is ``folder`` or lies under it, symlinks and ``..`` resolved."""
    return Path(path).resolve().is_relative_to(Path(folder).resolve())


def inside(pdir: str | os.PathLike, rel: str | os.PathLike) -> Path:
    """``pdir / rel``, refused (``OutsideFolder``) unless it stays inside ``pdir``."""
    path = Path(pdir) / rel
    if Path(rel).is_absolute() or not within(path, pdir):
        raise OutsideFolder(f"{os.fspath(rel)!r} leads outside {os.fspath(pdir)}")
    return path
