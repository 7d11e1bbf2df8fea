"""serving/shard.py: hosts' data folders number their participants apart, and counterbalancing
stays balanced across the whole study (within the stated tolerance: the number of hosts)."""

from __future__ import annotations

import random
from collections import Counter

import pytest
from helpers import shipped_smoke

from study_server.server.storage import ParticipantStore
from study_server.serving.shard import first_number, host_of, mark_host


def test_each_host_numbers_in_its_own_block(tmp_path):
    protocol = shipped_smoke()
    stores = {}
    for host in "abc":
        mark_host(tmp_path / host, host)
        stores[host] = ParticipantStore(tmp_path / host)
    ids = {h: [s.create(protocol)[0].id for _ in range(2)] for h, s in stores.items()}
    assert ids == {"a": ["P001", "P002"], "b": ["P10002", "P10003"], "c": ["P20003", "P20004"]}
    assert host_of(tmp_path / "b") == "b" and host_of(tmp_path / "elsewhere") is None
    assert first_number(None) == 1


def test_a_folder_of_another_host_is_refused(tmp_path):
    mark_host(tmp_path, "a")
    mark_host(tmp_path, "a")  # again: the same host
    with pytest.raises(ValueError, match="host a's data folder, not b's"):
        mark_host(tmp_path, "b")
    with pytest.raises(ValueError, match="one lower-case letter"):
        mark_host(tmp_path / "x", "B")


@pytest.mark.parametrize("hosts", [2, 3])
def test_orders_stay_balanced_across_hosts(tmp_path, hosts):
    """Arrivals spread over the hosts in any interleaving: the orders' counts over the whole
    study differ by at most the number of hosts; filled in turn, by at most one."""
    protocol = shipped_smoke()
    names = "abc"[:hosts]
    for turn_by_turn in (True, False):
        stores = []
        for h in names:
            mark_host(tmp_path / f"{turn_by_turn}{h}", h)
            stores.append(ParticipantStore(tmp_path / f"{turn_by_turn}{h}"))
        rng = random.Random(7)
        for i in range(24):
            store = stores[i % hosts] if turn_by_turn else rng.choice(stores)
            store.create(protocol)
            counts = Counter(r.order for s in stores for r in s.list())
            spread = max(counts.values()) - (min(counts.values()) if len(counts) > 1 else 0)
            assert spread <= (1 if turn_by_turn else hosts), (i, counts)
