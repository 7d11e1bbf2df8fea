"""The protocol's bonus rule (``[recruitment.bonus]``) and what it gives one participant.

Layout::

    [recruitment.bonus]
    per_landing = 0.05   # study currency (e.g. GBP) per landing: an episode ending in "success"
    max = 1.00           # at most this much per participant
    practice = false     # whether practice landings count (default: the copilot blocks' only)

Amounts are whole cents (the platform pays in the study's currency with two decimals), so a rule
that asks for a fraction of a cent fails at load. What a participant gets is computed from their
event log alone (``due``), and the rule's inputs are kept with every bonus paid (audit file).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from study_server.event_log import Kind

LANDING = "success"  # the env's outcome of a landing (lander/env.py)
# The most a rule may pay one participant: a typo (100 for 1.00) must not empty the account.
MAX_BONUS = 100.0


@dataclass(frozen=True)
class BonusRule:
    """A validated ``[recruitment.bonus]`` table."""

    per_landing_cents: int
    """What one landing pays, in cents of the study's currency."""
    max_cents: int
    """The most one participant gets, in cents."""
    practice: bool
    """Whether landings of the practice block (block 0) count."""

    def due(self, events: list[dict]) -> dict[str, Any]:
        """The rule's inputs and result for one participant's event log: ``landings`` (counted
        episodes that ended in a landing), ``episodes`` (counted episodes), the rule itself and
        ``cents`` (what is due)."""
        counted = [
            e
            for e in events
            if e.get("type") == Kind.EPISODE_END and (self.practice or e.get("block") != 0)
        ]
        landings = sum(1 for e in counted if e.get("outcome") == LANDING)
        return {
            "rule": "per_landing",
            "landings": landings,
            "episodes": len(counted),
            "per_landing_cents": self.per_landing_cents,
            "max_cents": self.max_cents,
            "practice": self.practice,
            "cents": min(landings * self.per_landing_cents, self.max_cents),
        }


def _cents(t: Any, name: str, value: float) -> int:
    cents = round(value * 100)
    if abs(cents - value * 100) > 1e-6:
        raise t.fail(name, f"must be whole cents (two decimals), got {value:g}")
    return cents


def parse_bonus(t: Any) -> BonusRule:
    """The ``[recruitment.bonus]`` table read from ``t`` (the protocol's table reader)."""
    per = t.number("per_landing", lo=0.01, hi=MAX_BONUS)
    top = t.number("max", lo=0.01, hi=MAX_BONUS)
    if top < per:
        raise t.fail("max", f"must be at least per_landing ({per:g}), got {top:g}")
    practice = t.get("practice", bool, default=False)
    t.done()
    return BonusRule(_cents(t, "per_landing", per), _cents(t, "max", top), practice)


def money(cents: int) -> str:
    """``125`` -> ``"1.25"``: the decimal amount the platform's bonus CSV takes."""
    return f"{cents // 100}.{cents % 100:02d}"
