"""A host's shard of the study: its data folder knows which host it is (``host.json``).

Each host serves its own participants from its own data folder, and the analysis reads several
folders together (``export``, ``analyze``, ``verify``), so participant IDs must never collide
across hosts: host ``a`` numbers its participants from 1 (``P001``), ``b`` from 10002
(``P10002``), ``c`` from 20003, and so on, in the ID form everything else reads. The block's
first number is shifted by the host's place so that each host's first participant takes a
different order where its shard's counts tie (``storage.choose_order`` breaks a tie with the
number): hosts filled in turn stay balanced across the whole study, and in any case the orders'
counts over all hosts differ by at most the number of hosts (each shard is balanced to within
one). The mark is
written by ``serve --host-id`` and read by every command that creates participants in the folder
(``participant new``, the open link, ``bot``), so none needs to be told again.
"""

from __future__ import annotations

import json
from pathlib import Path

from study_server.serving.routes import check_host_id
from study_server.writes import atomic_write_json

HOST_FILE = "host.json"
BLOCK = 10_000  # a host's numbers: it may create BLOCK - 1 before reaching the next host's


def host_of(root: Path) -> str | None:
    """The host id the data folder is marked with, or None (a single machine's study)."""
    try:
        data = json.loads((Path(root) / HOST_FILE).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        raise ValueError(f"{Path(root) / HOST_FILE}: unreadable ({e})") from None
    host = data.get("host_id") if isinstance(data, dict) else None
    if not isinstance(host, str):
        raise ValueError(f"{Path(root) / HOST_FILE}: no host_id in it")
    return check_host_id(host)


def mark_host(root: Path, host_id: str) -> None:
    """Mark ``root`` as host ``host_id``'s shard; ValueError if it is another host's."""
    check_host_id(host_id)
    current = host_of(root)
    if current == host_id:
        return
    if current is not None:
        raise ValueError(
            f"{root} is host {current}'s data folder, not {host_id}'s (its {HOST_FILE}): give "
            f"--host-id {current}, or another --data"
        )
    Path(root).mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(root) / HOST_FILE, {"host_id": host_id})


def first_number(host_id: str | None) -> int:
    """The first participant number of ``host_id``'s block (1 for a, or without a host)."""
    if host_id is None:
        return 1
    index = ord(check_host_id(host_id)) - ord("a")
    return index * BLOCK + 1 + index


def next_number(root: Path, numbers: list[int]) -> int:
    """The number of the next participant created in ``root`` (``numbers``: those there)."""
    host = host_of(root)
    base = first_number(host)
    mine = [n for n in numbers if base <= n < base + BLOCK - 1] if host is not None else numbers
    number = (mine[-1] + 1) if mine else base
    if host is not None and number >= base + BLOCK - 1:
        raise ValueError(f"host {host} has made {BLOCK} participants: its numbers are used up")
    return number
