"""Checked, durable writes: the one place a file of this project is written to disk.

Every writer of data (participant records, the event log, recordings, transitions,
checkpoints, reports) goes through here, so that all of them fail the same way: a write the
disk refuses (full, read-only, gone) raises ``WriteFailed`` with a one-line message, and it
never leaves a damaged file in place of a good one.

- ``atomic_write_bytes``: the bytes go to a temp file in the same folder, which is fsynced, its
  size checked, optionally read back (``check``), then renamed over the target and the folder
  fsynced; a reader sees the old file or the whole new one. On any failure the temp file is
  removed and the old file stays as it was.
- ``atomic_write_json``: ``atomic_write_bytes`` of an object as indented, key-sorted UTF-8 JSON
  (numpy scalars and arrays, paths, sets and tuples allowed): every JSON file of the project.
- ``append_synced``: one record appended to an open log and fsynced; on failure the log is cut
  back to where it was, so it never ends in half a record written by this process.
- ``free_bytes`` / ``free_space_problem``: what ``serve`` and ``participant new`` check against
  the protocol's ``min_free_mb`` before anyone takes part; ``write_problem``: that, and a real
  write, which is what a session stopped by a refused write waits for before it goes on.
"""

from __future__ import annotations

import contextlib
import errno as errno_codes
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


class WriteFailed(OSError):
    """A write the disk refused (or whose result did not read back): one line, naming the file
    and why. Nothing was replaced: the previous file, if any, is intact."""

    def __init__(self, message: str, errno: int | None = None):
        super().__init__(message)
        self.errno = errno


def _why(e: BaseException) -> str:
    """What went wrong, on one line."""
    if isinstance(e, OSError) and e.strerror and not isinstance(e, WriteFailed):
        return e.strerror
    lines = str(e).strip().splitlines()
    return lines[0] if lines else type(e).__name__


def failed(path: str | os.PathLike, e: BaseException) -> WriteFailed:
    """``e`` (an OSError or a failed check) as the one-line ``WriteFailed`` of ``path``."""
    if isinstance(e, WriteFailed):
        return e
    code = e.errno if isinstance(e, OSError) else None
    return WriteFailed(f"{path}: could not be written ({_why(e)})", code)


def fsync_dir(path: str | os.PathLike) -> None:
    """Make a rename or file creation in ``path`` durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        if n <= 0:  # pragma: no cover - os.write raises rather than return 0 on a full disk
            raise OSError(errno_codes.ENOSPC, os.strerror(errno_codes.ENOSPC))
        view = view[n:]


def atomic_write_bytes(
    path: str | os.PathLike,
    data: bytes,
    check: Callable[[Path], None] | None = None,
) -> None:
    """Write ``data`` to ``path`` so that the file is either the old one or the complete new one.

    ``check(temp_path)``: read the written file back (e.g. with the reader of its format) and
    raise if it is not right; it runs after the fsync and before the rename. Raises
    ``WriteFailed`` (the old file untouched) when any step fails.
    """
    path = Path(path)
    tmp: str | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            umask = os.umask(0)
            os.umask(umask)
            os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual mode
            _write_all(fd, data)
            os.fsync(fd)
            size = os.fstat(fd).st_size
        finally:
            os.close(fd)
        if size != len(data):
            raise WriteFailed(f"{path}: could not be written ({size} of {len(data)} bytes)")
        if check is not None:
            try:
                check(Path(tmp))
            except Exception as e:
                raise WriteFailed(f"{path}: did not read back ({_why(e)})") from e
        os.replace(tmp, path)
        tmp = None
        fsync_dir(path.parent)
    except BaseException as e:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        if isinstance(e, OSError):  # the disk's answer; anything else is a bug of the caller
            raise failed(path, e) from e
        raise


def append_synced(fd: int, data: bytes, name: str | os.PathLike) -> None:
    """Append ``data`` to the file open at ``fd`` (``O_APPEND``) and fsync it; ``WriteFailed``
    naming ``name`` when the disk refuses, with the file cut back to its previous end."""
    end = os.lseek(fd, 0, os.SEEK_END)
    try:
        _write_all(fd, data)
        os.fsync(fd)
    except OSError as e:
        with contextlib.suppress(OSError):
            os.ftruncate(fd, end)
            os.fsync(fd)
        raise failed(name, e) from e


def free_bytes(folder: str | os.PathLike) -> int:
    """Bytes an unprivileged writer may still use on the file system holding ``folder`` (or its
    nearest existing parent)."""
    p = Path(folder).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return shutil.disk_usage(p).free


def free_space_problem(folder: str | os.PathLike, min_free_mb: float) -> str | None:
    """One line when ``folder`` has less than ``min_free_mb`` MB free, else None."""
    free = free_bytes(folder)
    if free >= min_free_mb * 1e6:
        return None
    return (
        f"{folder}: only {free / 1e6:.1f} MB free, the protocol's min_free_mb is "
        f"{min_free_mb:g} (about one whole session's recordings): free some space or use "
        "another data folder"
    )


WRITE_CHECK_BYTES = 64 * 1024  # a real write, as a checkpoint's or a recording's first blocks


def write_problem(folder: str | os.PathLike, min_free_mb: float) -> str | None:
    """One line when ``folder`` would refuse the next recordings: less than ``min_free_mb`` MB
    free (``free_space_problem``), or a write of ``WRITE_CHECK_BYTES`` refused (read-only, gone,
    a quota); None when both pass. The check file is removed again."""
    low = free_space_problem(folder, min_free_mb)
    if low is not None:
        return low
    probe = Path(folder) / ".write-check"
    try:
        atomic_write_bytes(probe, b"\0" * WRITE_CHECK_BYTES)
    except WriteFailed as e:
        return str(e)
    finally:
        with contextlib.suppress(OSError):
            probe.unlink()
    return None


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dumps(obj: Any, **kw) -> str:
    """JSON with numpy scalars/arrays and Paths allowed (what the recorder is handed)."""
    return json.dumps(obj, default=_json_default, ensure_ascii=False, **kw)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """``atomic_write_bytes`` of ``obj`` as indented, key-sorted UTF-8 JSON."""
    atomic_write_bytes(path, (dumps(obj, indent=2, sort_keys=True) + "\n").encode("utf-8"))
