"""Where results came from: the code version and sha256s.

Used by every writer of data (participant records, checkpoints, reports) so that all of them
name the same code version. The checked atomic writes they use live in ``study_server.writes``
(``atomic_write_bytes`` and ``fsync_dir`` are importable from here too).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import subprocess
from pathlib import Path

from study_server.paths import PROJECT as REPO
from study_server.paths import shown

# Re-exported for their importers; the one definition is in writes.
from study_server.writes import atomic_write_bytes as atomic_write_bytes
from study_server.writes import fsync_dir as fsync_dir


def git_version() -> dict:
    """``{"commit": HEAD sha or None, "dirty": bool or None}`` of the checkout we run from."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=5
        )
        if head.returncode != 0:
            return {"commit": None, "dirty": None}
        status = subprocess.run(
            ["git", "status", "--porcelain"], cwd=REPO, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired):
        return {"commit": None, "dirty": None}
    dirty = status.returncode != 0 or bool(status.stdout.strip())
    return {"commit": head.stdout.strip(), "dirty": dirty}


def portable_command(argv: list[str]) -> list[str]:
    """``argv`` as a command anyone can run in a clone: the program's path, which names this
    machine's folders (``/home/x/.venv/bin/study-server``, or ``.../study_server/cli.py`` under
    ``python -m``), becomes ``study-server``, or the script's path within the project."""
    if not argv:
        return []
    program = Path(argv[0])
    if program.name == "study-server" or program.parts[-2:] == ("study_server", "cli.py"):
        return ["study-server", *argv[1:]]
    within = shown(program.resolve())  # the project's one rule for a path inside it
    return [within.as_posix() if not within.is_absolute() else program.name, *argv[1:]]


@functools.cache
def startup_git_version() -> dict:
    """``git_version()`` as it was when this process first asked (``study-server`` asks at
    start): the code a long run imported, not what HEAD has become by the time it writes."""
    return git_version()


def code_version() -> str:
    """HEAD sha (+ "-dirty" with uncommitted changes), else the installed package version."""
    v = git_version()
    if v["commit"]:
        return v["commit"] + ("-dirty" if v["dirty"] else "")
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("study-server")
    except PackageNotFoundError:
        return "unknown"


def uncommitted_sha256() -> str | None:
    """sha256 of the checkout's uncommitted changes: the diff of tracked files against HEAD and
    the paths and contents of untracked files git does not ignore. Two checkouts of one commit
    with the same changes give the same hash. None where git cannot tell."""
    try:
        diff = subprocess.run(
            ["git", "diff", "HEAD", "--binary"], cwd=REPO, capture_output=True, timeout=30
        )
        others = subprocess.run(
            ["git", "ls-files", "-z", "--others", "--exclude-standard"],
            cwd=REPO,
            capture_output=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    if diff.returncode != 0 or others.returncode != 0:
        return None
    h = hashlib.sha256(diff.stdout)
    for name in sorted(n for n in others.stdout.split(b"\0") if n):
        h.update(b"\0" + name + b"\0")
        with contextlib.suppress(OSError):  # deleted since git listed it
            h.update((REPO / os.fsdecode(name)).read_bytes())
    return h.hexdigest()


def source_sha256() -> str:
    """sha256 of the ``study_server`` package's Python source as it is on disk (paths and bytes).

    Names the code a process runs even where ``git_version`` cannot (uncommitted edits, an
    installed copy without git): two processes with the same digest import the same code.
    """
    package = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        digest.update(path.relative_to(package).as_posix().encode() + b"\0")
        digest.update(hashlib.sha256(path.read_bytes()).digest())
    return digest.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes, read in 1 MiB chunks (recordings can be large)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
