"""The steps of the episode being recorded: in memory for its ``.rrd``, and on disk in its
journal ``rrd/<episode_key>.partial.jsonl`` (one ``rrd_format.step_json`` line a step, flushed
about once a second by the recorder's thread), so that an episode cut off by a crash still has
its steps.

A journal whose episode will never end (the session aborted it, another episode began without
it ending, or the process died: ``set_aside_partials`` at the next start) is renamed
``<episode_key>.aborted.jsonl`` and kept for audit, never part of ``session.rrd``. A journal the
disk refuses is dropped (the steps stay in memory for the ``.rrd``) and its ``WriteFailed`` goes
to ``fail``, which stops the session at its next check. Used by the recorder's one thread only.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from study_server.server.participant_folder import inside
from study_server.server.rrd_format import StepRecord, step_json
from study_server.writes import WriteFailed, dumps, failed, fsync_dir


def set_aside_partials(pdir: Path, rrd_dir: Path, transitions_dir: Path) -> list[str]:
    """At a recorder's start: every journal left by a process that died mid-episode becomes
    ``.aborted.jsonl`` (their episode keys, in order), and half-written temp files go."""
    keys = []
    try:  # a folder that refuses (read-only, immutable): the one-line WriteFailed, no session
        for p in sorted(rrd_dir.glob("*.partial.jsonl")):
            key = p.name.removesuffix(".partial.jsonl")
            os.replace(p, rrd_dir / f"{key}.aborted.jsonl")
            keys.append(key)
        for d in (pdir, rrd_dir, transitions_dir):
            for p in d.glob(".*.tmp"):  # a half-written temp file is never data
                p.unlink(missing_ok=True)
    except OSError as e:
        raise failed(e.filename or rrd_dir, e) from e
    if keys:
        fsync_dir(rrd_dir)
    return keys


class StepJournal:
    """The open episodes' steps (one at a time) and their journals."""

    def __init__(self, rrd_dir: Path, fail: Callable[[WriteFailed], None], aborted: list[str]):
        self.rrd_dir = rrd_dir
        self._fail = fail
        self.aborted = aborted  # episode keys set aside (the recorder's list, appended to)
        self._steps: dict[str, list[StepRecord]] = {}
        self._files: dict[str, Any] = {}

    def __bool__(self) -> bool:
        """An episode has steps not yet written to its ``.rrd``."""
        return bool(self._steps)

    def add(self, key: str, step: StepRecord) -> None:
        if key not in self._steps:
            # One episode at a time: steps of a new key mean an earlier unfinished episode
            # was abandoned (e.g. aborted by the session); keep its steps aside.
            for old in list(self._steps):
                self.set_aside(old)
            self._steps[key] = []
            path = inside(self.rrd_dir, f"{key}.partial.jsonl")
            try:
                self._files[key] = open(path, "a")  # noqa: SIM115 (open for the episode)
            except OSError as e:
                self._fail(failed(path, e))
        self._steps[key].append(step)
        if key in self._files:
            try:
                self._files[key].write(dumps(step_json(step)) + "\n")
            except OSError as e:
                self._drop(key, e)

    def take(self, key: str) -> list[StepRecord]:
        """The episode's steps, to write its ``.rrd``; its journal is closed (and stays on disk
        until ``written``)."""
        steps = self._steps.pop(key, [])
        f = self._files.pop(key, None)
        if f is not None:
            with contextlib.suppress(OSError):  # its last lines may not fit any more
                f.close()
        return steps

    def written(self, key: str) -> None:
        """The episode's ``.rrd`` is on disk: its journal is no longer needed. (Where the
        ``.rrd`` failed, the journal is kept: it is then the only copy of the steps.)"""
        (self.rrd_dir / f"{key}.partial.jsonl").unlink(missing_ok=True)

    def set_aside(self, key: str) -> None:
        """The episode will never end: its journal becomes ``.aborted.jsonl``."""
        self._steps.pop(key, None)
        f = self._files.pop(key, None)
        if f is not None:
            with contextlib.suppress(OSError):
                f.close()
            os.replace(self.rrd_dir / f"{key}.partial.jsonl", self.rrd_dir / f"{key}.aborted.jsonl")
            self.aborted.append(key)

    def flush(self) -> None:
        for key, f in list(self._files.items()):
            try:
                f.flush()
            except OSError as e:
                self._drop(key, e)

    def close(self) -> None:
        for f in self._files.values():
            with contextlib.suppress(OSError):
                f.close()

    def _drop(self, key: str, e: OSError) -> None:
        """The disk refused the journal: the steps stay in memory (for the .rrd)."""
        f = self._files.pop(key)
        self._fail(failed(inside(self.rrd_dir, f"{key}.partial.jsonl"), e))
        with contextlib.suppress(OSError):
            f.close()
