"""Issue 27, "counterbalancing that holds under a launch": assignment balances those finished and
those still in progress together (abandoned and screened-out participants given back), so that
20 near-simultaneous open-link arrivals, through two servers on one data folder, leave the two
orders (and, within each order, the two comparison directions) at most one apart. Counting
completions only, every arrival after one completion got the other order."""

from __future__ import annotations

import threading
from collections import Counter

from helpers import REPO, SMOKE

from study_server.server.open_link import OpenLink
from study_server.server.protocol import load_protocol
from study_server.server.storage import EVENTS, NOT_IN_PROGRESS, EventLog, ParticipantStore

RECRUITMENT = '\n[recruitment]\nplatform = "prolific"\ncompletion_code = "C1A2B3C4"\n'


def rid(n: int) -> str:
    return f"{n:024x}"  # the form of a Prolific ID


def enter(store: ParticipantStore, pid: str, *phases: str) -> None:
    """The phases a session enters, appended to the participant's log as a session writes them."""
    log = EventLog(store.dir(pid) / EVENTS)
    for phase in phases:
        log.append("phase", phase=phase)
    log.close()


def test_twenty_simultaneous_arrivals_leave_the_orders_at_most_one_apart(tmp_path):
    path = tmp_path / "protocols" / "x.toml"
    path.parent.mkdir()
    path.write_text(SMOKE.read_text(encoding="utf-8") + RECRUITMENT, encoding="utf-8")
    protocol = load_protocol(path, root=REPO, check_files=False)
    root = tmp_path / "participants"
    first = OpenLink(ParticipantStore(root), protocol)
    store = first.store
    # Before the launch: one finished, one abandoned, one screened out (the last two given back).
    for n, phases in enumerate(
        [("consent", "survey", "done"), ("consent", "abandoned"), ("screened_out",)]
    ):
        arrival = first.arrive({"study": "smoke", "PROLIFIC_PID": rid(n)})
        assert arrival.kind == "created"
        enter(store, arrival.record.id, *phases)
    assert [store.status(p) for p in ("P001", "P002", "P003")] == [
        "done", "abandoned", "screened_out",
    ]  # fmt: skip

    # The launch: 20 arrivals at once, half through each of two servers on the same folder.
    links = [OpenLink(ParticipantStore(root), protocol, per_minute=100) for _ in range(2)]
    barrier = threading.Barrier(20)
    kinds: list[str] = []

    def arrive(n: int) -> None:
        barrier.wait()
        kinds.append(links[n % 2].arrive({"study": "smoke", "PROLIFIC_PID": rid(100 + n)}).kind)

    threads = [threading.Thread(target=arrive, args=(n,)) for n in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert kinds == ["created"] * 20

    counted = [
        r for r in store.list() if store.status(r.id) == "done" or store.status(r.id) not in
        NOT_IN_PROGRESS
    ]  # fmt: skip
    assert len(counted) == 21
    orders = Counter(r.order for r in counted)
    assert set(orders) == set(protocol.orders())
    assert max(orders.values()) - min(orders.values()) <= 1, orders
    for order in protocol.orders():
        directions = Counter(r.comparison_reversed for r in counted if r.order == order)
        assert abs(directions[True] - directions[False]) <= 1, (order, directions)
