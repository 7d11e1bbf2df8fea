"""``study-server lock``: a pre-registration lock of what a study runs, and its check.

A lock file (JSON) freezes the sha256 of everything that decides what participants meet and what
the analysis computes: the protocol file, its texts, every condition's starting copilot
checkpoint, the code version (a clean commit, unless ``--allow-dirty``: then the lock says so and
holds the hash of the uncommitted changes) and the analysis command to be run on the data.

``serve --lock`` compares the lock with what it is about to serve (``differences``) and refuses
to start on any difference, one line each; every session it runs records the lock's sha256 in its
``session_open`` event, and ``analyze --lock`` reports who ran under the lock and who did not.
The lock's sha256 is that of the file's bytes: the hash to quote in a pre-registration.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from study_server.provenance import (
    atomic_write_bytes,
    code_version,
    git_version,
    sha256_bytes,
    sha256_file,
    uncommitted_sha256,
)
from study_server.server.protocol import Protocol, ProtocolError, load_protocol

LOCK_FORMAT = "study-server.lock/1"


class LockError(ValueError):
    """A lock file cannot be read or is not a lock; the message is ``file: problem``."""


@dataclass(frozen=True)
class Lock:
    """A lock file read back: its path, the sha256 of its bytes and its contents."""

    path: Path
    sha256: str
    data: dict[str, Any]

    @property
    def protocol_sha256(self) -> str:
        return self.data["protocol"]["sha256"]

    @property
    def analysis(self) -> str:
        return self.data["analysis"]

    @property
    def code_version(self) -> str:
        return self.data["code"]["version"]


def _shown(path: Path, root: Path) -> str:
    """``path`` relative to the protocol's root where it lies inside it (informative only: the
    check compares hashes)."""
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return str(path.resolve())


def _files(protocol: Protocol) -> dict[str, dict[str, dict[str, str]]]:
    """The protocol's texts and checkpoints: ``{"texts": {key: {path, sha256}}, "checkpoints":
    {condition: {path, sha256}}}``, hashed from the files as they are now."""
    root = protocol.root

    def entry(path: Path) -> dict[str, str]:
        return {"path": _shown(path, root), "sha256": sha256_file(path)}

    return {
        "texts": {key: entry(p) for key, p in sorted(protocol.text_paths.items())},
        "checkpoints": {name: entry(c.checkpoint) for name, c in protocol.conditions.items()},
    }


def _code() -> dict[str, Any]:
    git = git_version()
    return {
        "version": code_version(),
        "commit": git["commit"],
        "dirty": git["dirty"],
        # What a dirty tree held; with it, a lock made on a dirty tree still pins the code.
        "uncommitted_sha256": uncommitted_sha256() if git["dirty"] else None,
    }


def freeze(protocol: Protocol, analysis: str) -> dict[str, Any]:
    """The lock's contents for ``protocol`` as it is on disk now and the code running now."""
    return {
        "format": LOCK_FORMAT,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "protocol": {
            "name": protocol.name,
            "path": _shown(protocol.path, protocol.root),
            "sha256": protocol.sha256,
        },
        **_files(protocol),
        "code": _code(),
        "analysis": analysis,
    }


def lock_bytes(data: dict[str, Any]) -> bytes:
    return (json.dumps(data, indent=2, sort_keys=True) + "\n").encode("utf-8")


def read_lock(path: str | Path) -> Lock:
    """Read and check the shape of a lock file; ``LockError`` (one line) when it is not one."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise LockError(f"{path}: cannot read: {e.strerror or e}") from None
    try:
        data = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LockError(f"{path}: not a lock file (not JSON: {e})") from None
    if not isinstance(data, dict) or data.get("format") != LOCK_FORMAT:
        raise LockError(f'{path}: not a lock file (no "format": "{LOCK_FORMAT}")')
    shapes = {"protocol": dict, "texts": dict, "checkpoints": dict, "code": dict, "analysis": str}
    for key, kind in shapes.items():
        if not isinstance(data.get(key), kind):
            raise LockError(f"{path}: {key}: missing or malformed")
    entries = [("protocol", data["protocol"])] + [
        (f"{group}.{name}", entry)
        for group in ("texts", "checkpoints")
        for name, entry in data[group].items()
    ]
    for key, entry in entries:
        if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
            raise LockError(f"{path}: {key}.sha256: missing or malformed")
    if not isinstance(data["code"].get("version"), str):
        raise LockError(f"{path}: code.version: missing or malformed")
    return Lock(path, sha256_bytes(raw), data)


def differences(lock: Lock, protocol: Protocol) -> list[str]:
    """What differs between ``lock`` and ``protocol`` (its files as they are now) and the code
    running now, one line each; empty: everything is as locked."""
    out: list[str] = []
    locked = lock.data
    if protocol.sha256 != lock.protocol_sha256:
        out.append(
            f"protocol: {protocol.path} has sha256 {protocol.sha256}, "
            f"the lock has {lock.protocol_sha256} ({locked['protocol'].get('path')})"
        )
    now = _files(protocol)
    for group, key_of in (("texts", "texts.{}"), ("checkpoints", "conditions.{}.checkpoint")):
        for name in sorted(set(now[group]) | set(locked[group])):
            key = key_of.format(name)
            have, want = now[group].get(name), locked[group].get(name)
            if want is None:
                out.append(f"{key}: {have['path']} is not in the lock")
            elif have is None:
                out.append(f"{key}: locked ({want.get('path')}), not in the protocol")
            elif have["sha256"] != want["sha256"]:
                out.append(
                    f"{key}: {have['path']} has sha256 {have['sha256']}, "
                    f"the lock has {want['sha256']}"
                )
    code, want = _code(), locked["code"]
    if code["version"] != want["version"]:
        out.append(f"code version: running {code['version']}, the lock has {want['version']}")
    elif code["uncommitted_sha256"] != want.get("uncommitted_sha256"):
        out.append(
            f"code version: the uncommitted changes on {code['version']} differ from the locked "
            f"ones (sha256 {code['uncommitted_sha256']}, the lock has "
            f"{want.get('uncommitted_sha256')})"
        )
    return out


def check_lock(path: str | Path, protocol: Protocol) -> Lock:
    """The lock at ``path`` when ``protocol`` and the code match it; ``SystemExit(1)`` after one
    ``error:`` line per difference (or one for an unreadable lock) otherwise."""
    try:
        lock = read_lock(path)
    except LockError as e:
        raise SystemExit(f"error: {e}") from None
    diffs = differences(lock, protocol)
    if diffs:
        for d in diffs:
            print(f"error: {path}: {d}", file=sys.stderr)
        raise SystemExit(1)
    return lock


def default_analysis(protocol: Protocol, lock: Path) -> str:
    return f"study-server analyze --data participants --out reports/{protocol.name} --lock {lock}"


@dataclass
class LockConfig:
    """Freeze the sha256 of the protocol, its texts and copilots, the code version and the
    analysis command in a lock file, for a pre-registration; `serve --lock` then refuses to
    start on any difference and every session records the lock's sha256."""

    protocol: Path
    """Protocol file to lock (checked on load as `serve --help` describes)."""
    out: Path = Path("study.lock")
    """The lock file to write (JSON). An existing one is kept unless --overwrite."""
    analysis: str | None = None
    """The analysis command to be run on the data, as pre-registered (default: `study-server
    analyze --data participants --out reports/<protocol name> --lock <out>`)."""
    allow_dirty: bool = False
    """Lock a checkout with uncommitted changes (the lock records that, and their sha256)."""
    overwrite: bool = False
    """Replace an existing lock file (a pre-registered lock is otherwise never overwritten)."""
    allow_outside_paths: bool = False
    """Let the protocol's texts and checkpoints lie anywhere (as serve --allow-outside-paths)."""

    def run(self) -> Lock:
        try:
            protocol = load_protocol(self.protocol, allow_outside=self.allow_outside_paths)
        except ProtocolError as e:  # the same one line as `serve`
            raise SystemExit(f"error: {e}") from None
        if self.out.exists() and not self.overwrite:
            raise SystemExit(f"error: {self.out} exists: pass --overwrite to replace the lock")
        data = freeze(protocol, self.analysis or default_analysis(protocol, self.out))
        if data["code"]["dirty"] and not self.allow_dirty:
            raise SystemExit(
                f"error: the checkout has uncommitted changes ({data['code']['version']}): "
                "commit them, or pass --allow-dirty to lock them as they are"
            )
        atomic_write_bytes(self.out, lock_bytes(data))
        lock = read_lock(self.out)
        print(
            f"{self.out}: sha256 {lock.sha256}\n"
            f"  protocol {protocol.name} ({protocol.path}), {len(data['texts'])} texts, "
            f"{len(data['checkpoints'])} copilots, code {data['code']['version']}\n"
            f"  analysis: {data['analysis']}",
            flush=True,
        )
        return lock
