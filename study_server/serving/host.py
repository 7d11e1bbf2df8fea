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

A participant holds a place from their first page (their session's first event: a personal
link made with ``participant new`` holds none until it is opened) until their session ends
(done, withdrawn, abandoned, ...) or nothing of theirs was written for ``HOLD_S``; an arrival
the entry sent on holds one for ``PENDING_S`` until it holds its own: an open-link arrival until
its participant exists, a personal link until its session has started. The front lets a
personal link that has not started in only where there is a place (``where``'s ``started``);
one that has always gets back in.
"""

from __future__ import annotations

import json
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

from study_server.event_log import Kind
from study_server.server import recruitment_ids
from study_server.server.recruitment import STUDY_PARAM
from study_server.server.storage import NOT_IN_PROGRESS, ParticipantStore, participant_status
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


def started(events: list[dict]) -> bool:
    """Whether a participant's log shows a session (anything after its ``created`` event)."""
    return any(e.get("type") != Kind.CREATED for e in events)


def participants_in_session(store: ParticipantStore) -> int:
    """Participants of ``store`` holding a place: started, in progress, with an event in the
    last ``HOLD_S``."""
    now, live = time.time(), 0
    for record in store.list():
        events = store.dir(record.id) / "events.jsonl"
        try:
            recent = now - events.stat().st_mtime < HOLD_S
        except OSError:
            continue
        if not recent:
            continue
        log = store.events(record.id)
        if started(log) and participant_status(store.dir(record.id), log) not in NOT_IN_PROGRESS:
            live += 1
    return live


class HostLoad:
    """How many participants this host's data folder has at the moment (thread-safe)."""

    def __init__(self, store: ParticipantStore, host_id: str, capacity: int):
        self.store, self.host_id, self.capacity = store, host_id, capacity
        # ("rid", study, recruiting ID) or ("p", participant) -> when the entry sent it on
        self._pending: dict[tuple[str, ...], float] = {}
        self._lock = threading.Lock()
        self._counted = (0.0, 0)

    def live(self) -> int:
        with self._lock:
            at, count = self._counted
            if time.monotonic() - at > CACHE_S:
                count = participants_in_session(self.store)
                self._counted = (time.monotonic(), count)
            cutoff = time.monotonic() - PENDING_S
            self._pending = {
                k: t for k, t in self._pending.items() if t > cutoff and not self._holds(k)
            }
            return count + len(self._pending)

    def _holds(self, key: tuple[str, ...]) -> bool:
        """Whether a pending arrival holds a place of its own now (and is counted as such)."""
        pid = key[1] if key[0] == "p" else recruitment_ids.lookup(self.store.root, *key[1:])
        return pid is not None and started(self.store.events(pid))

    def arriving(self, query: str, id_param: str | None) -> None:
        """A page sent on to a worker: an open-link arrival whose participant does not exist
        yet, or a personal link whose session has not started, holds a place until it holds
        its own (or for PENDING_S)."""
        params = {k: v[0] for k, v in urllib.parse.parse_qs(query).items()}
        token = params.get("p", "").strip()[:200]
        study, rid = params.get(STUDY_PARAM, ""), params.get(id_param or "", "")
        if token:
            record = self.store.by_token(token)
            key: tuple[str, ...] = ("p", record.id) if record is not None else ()
        else:
            key = ("rid", study, rid[:200]) if study and rid else ()
        if key and not self._holds(key):
            with self._lock:
                self._pending[key] = time.monotonic()

    def report(self) -> dict:
        return {
            "host": self.host_id,
            "live": self.live(),
            "capacity": self.capacity,
            "draining": draining(self.store.root),  # no new arrival (serving/drain.py)
        }


def holder(store: ParticipantStore, query: str, id_param: str | None) -> str | None:
    """The participant of ``query`` (a link's ``p`` or the open link's study and recruiting
    ID) if this host holds them."""
    params = {k: v[0] for k, v in urllib.parse.parse_qs(query).items()}
    token = params.get("p", "").strip()
    if token:
        record = store.by_token(token[:200])
        return record.id if record is not None else None
    study, rid = params.get(STUDY_PARAM, ""), params.get(id_param or "", "")
    if study and rid:
        return recruitment_ids.lookup(Path(store.root), study, rid)
    return None


def answer(path: str, query: str, load: HostLoad, id_param: str | None) -> tuple[int, bytes]:
    """The entry's answer to the front on ``path`` (LOAD_PATH or WHERE_PATH)."""
    if path == LOAD_PATH:
        return 200, json.dumps(load.report()).encode()
    pid = holder(load.store, query, id_param)
    body: dict = {"host": load.host_id, "found": pid is not None}
    if pid is not None:  # a session begun gets back in; one not yet needs a free place
        body["started"] = started(load.store.events(pid))
    return (200 if pid else 404), json.dumps(body).encode()
