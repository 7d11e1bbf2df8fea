"""Counterbalancing: which condition order, and which direction of the comparison items, a new
participant gets, from the orders and statuses of those already in the study."""

from __future__ import annotations

from collections import Counter

from study_server.server.protocol import Protocol

# Statuses that will never complete, or have: not counted as in progress by assignment. "idle":
# unfinished and away past the protocol's limits (idle.py; assignment only, never recorded).
NOT_IN_PROGRESS = (
    "done", "withdrawn", "abandoned", "screened_out", "idle", "returned", "timed_out"
)  # fmt: skip


def choose_order(
    protocol: Protocol, number: int, others: list[tuple[tuple[str, ...], str]]
) -> tuple[str, ...]:
    """The condition order for participant ``number`` given ``others`` as (order, status).

    Balanced on those finished (status "done") and those still in progress together: the order
    fewer of them have wins (withdrawn, abandoned, timed-out, screened-out and idle ones are given
    back: they will never complete); a tie goes to the order with fewer completions, and a remaining
    tie alternates with (protocol seed + number). Counting completions only overshot under a
    launch: after one completion every new arrival got the other order (issue 27).
    """
    orders = protocol.orders()
    done = Counter(o for o, s in others if s == "done")
    running = Counter(o for o, s in others if s not in NOT_IN_PROGRESS)
    key = {o: (done[o] + running[o], done[o]) for o in orders}
    best = min(key.values())
    tied = [o for o in orders if key[o] == best]
    return tied[(protocol.seed + number) % len(tied)]


def choose_comparison_reversed(
    protocol: Protocol,
    number: int,
    order: tuple[str, ...],
    others: list[tuple[tuple[str, ...], bool, str]],
) -> bool:
    """Whether participant ``number`` (given ``order``) reads the comparison items reversed;
    ``others`` are (order, reversed, status) of the protocol's other participants.

    Balanced within each order (so direction and order are crossed), as ``choose_order`` is:
    fewer finished and in progress together, then fewer finished; a remaining tie alternates with
    (protocol seed + number // 2), so two consecutive participants (who get different orders)
    also get different directions. Always False when the protocol does not counterbalance.
    """
    if not protocol.counterbalance_comparison:
        return False
    same = [(r, s) for o, r, s in others if o == order]
    done = Counter(r for r, s in same if s == "done")
    running = Counter(r for r, s in same if s not in NOT_IN_PROGRESS)
    key = {r: (done[r] + running[r], done[r]) for r in (False, True)}
    best = min(key.values())
    tied = [r for r in (False, True) if key[r] == best]
    return tied[(protocol.seed + number // 2) % len(tied)]
