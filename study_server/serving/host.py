"""A host of a study served from several machines: its options, its load, its answers to the front.

On each host ``serve --host-id b --workers N`` runs the entry of ``web/workers.py`` at
``--port`` and N serving processes after it. Besides sending pages on to the workers, the entry
answers the front (``study-server front``, on the machine with nginx) on two internal paths
that nginx never routes from outside (it routes only ``/s/b/`` exactly to the entry):

- ``/_study/load``: this host's id, its participants at the moment, its capacity
  (``--max-concurrent``) and whether it is draining (``study-server drain``), so the front
  sends a first arrival where there is a free place, never to a host that drains;
- ``/_study/where?p=<token>`` or ``?study=<name>&<id param>=<recruiting ID>``: 200 if this
  host's data folder holds that participant, else 404, so a link or a recruiting ID comes back
  to the host that has them, whichever host the front would pick now.

A participant holds a place from their first page until their session ends (done, withdrawn,
abandoned, ...) or nothing of theirs was written for ``HOLD_S``; an open-link arrival the
entry sent on holds one for ``PENDING_S`` until their participant exists.
"""

from __future__ import annotations

import json
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

from study_server.server import recruitment_ids
from study_server.server.recruitment import STUDY_PARAM
from study_server.server.storage import NOT_IN_PROGRESS, ParticipantStore
from study_server.serving.drain import draining

HOLD_S = 300.0  # a participant with no event this long holds no place (their page is gone)
PENDING_S = 120.0  # an open-link arrival sent on, whose participant does not exist yet
CACHE_S = 1.0  # the load is counted at most once a second
DEFAULT_CAPACITY = 8  # README, "How many participants at once": 8 at p99 <= 25 ms on 2 cores
LOAD_PATH, WHERE_PATH = "/_study/load", "/_study/where"


@dataclass(frozen=True)
class HostOptions:
    """`serve` on one host of a study served from several machines (docs/deployment.md)."""

    host_id: str | None = None
    """This host's letter (a, b, ...) in a study served from several machines behind one front:
    its processes are reached at /s/<letter><n>/, its data folder is marked as its shard and
    numbers its participants in a block of its own (b: P10002 on), and the entry at --port
    answers the front (`study-server front`). Implies the entry even with --workers 1."""
    max_concurrent: int = DEFAULT_CAPACITY
    """Participants this host takes at once (the front sends nobody new beyond it); the
    default is the bench's figure for a 2-core machine with one process per participant."""

    def __post_init__(self) -> None:
        if not self.max_concurrent >= 1:
            raise ValueError(f"--max-concurrent must be >= 1, got {self.max_concurrent}")


ENTRY_ONLY = tuple(HostOptions.__dataclass_fields__)  # not passed on to the workers


def participants_in_session(store: ParticipantStore) -> int:
    """Participants of ``store`` holding a place: in progress, with an event in the last
    ``HOLD_S``."""
    now, live = time.time(), 0
    for record in store.list():
        events = store.dir(record.id) / "events.jsonl"
        try:
            recent = now - events.stat().st_mtime < HOLD_S
        except OSError:
            continue
        if recent and store.status(record.id) not in NOT_IN_PROGRESS:
            live += 1
    return live


class HostLoad:
    """How many participants this host's data folder has at the moment (thread-safe)."""

    def __init__(self, store: ParticipantStore, host_id: str, capacity: int):
        self.store, self.host_id, self.capacity = store, host_id, capacity
        self._pending: dict[tuple[str, str], float] = {}  # (study, recruiting ID) -> sent at
        self._lock = threading.Lock()
        self._counted = (0.0, 0)

    def live(self) -> int:
        with self._lock:
            at, count = self._counted
            if time.monotonic() - at > CACHE_S:
                count = participants_in_session(self.store)
                self._counted = (time.monotonic(), count)
            cutoff = time.monotonic() - PENDING_S
            root = Path(self.store.root)
            self._pending = {
                k: t
                for k, t in self._pending.items()
                if t > cutoff and recruitment_ids.lookup(root, *k) is None  # not yet counted
            }
            return count + len(self._pending)

    def arriving(self, query: str, id_param: str | None) -> None:
        """A page sent on to a worker: an open-link arrival whose participant does not exist
        yet holds a place until it does (or for PENDING_S)."""
        params = {k: v[0] for k, v in urllib.parse.parse_qs(query).items()}
        study, rid = params.get(STUDY_PARAM, ""), params.get(id_param or "", "")
        if not (study and rid) or params.get("p"):
            return
        if recruitment_ids.lookup(Path(self.store.root), study, rid) is None:
            with self._lock:
                self._pending[(study, rid[:200])] = time.monotonic()

    def report(self) -> dict:
        return {
            "host": self.host_id,
            "live": self.live(),
            "capacity": self.capacity,
            "draining": draining(self.store.root),  # no new arrival (serving/drain.py)
        }


def knows(store: ParticipantStore, query: str, id_param: str | None) -> bool:
    """Whether this host holds the participant of ``query`` (a link's ``p`` or the open link's
    study and recruiting ID)."""
    params = {k: v[0] for k, v in urllib.parse.parse_qs(query).items()}
    token = params.get("p", "").strip()
    if token:
        return store.by_token(token[:200]) is not None
    study, rid = params.get(STUDY_PARAM, ""), params.get(id_param or "", "")
    if study and rid:
        return recruitment_ids.lookup(Path(store.root), study, rid) is not None
    return False


def answer(path: str, query: str, load: HostLoad, id_param: str | None) -> tuple[int, bytes]:
    """The entry's answer to the front on ``path`` (LOAD_PATH or WHERE_PATH)."""
    if path == LOAD_PATH:
        return 200, json.dumps(load.report()).encode()
    found = knows(load.store, query, id_param)
    return (200 if found else 404), json.dumps({"host": load.host_id, "found": found}).encode()
