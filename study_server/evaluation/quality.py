"""The protocol's quality rules (``[quality]``, ``protocol.QualityRules``) applied to recorded
episodes, and each participant's connection record (aborted episodes, reloads, takeovers,
disconnects), from the event log alone.

An episode a rule leaves out stays in the data and in ``episodes.csv`` with its reason; it
counts in no success rate. A rule whose measurement an episode lacks (no page measured it:
bots, recordings made before the page reported) does not apply to it. Only aborts the
participant's page caused (``server.aborts.PAGE_REASONS``) count against a participant. Every
reason ends with the rule that made it, as the protocol names it (``rule("min_fps")``:
"[quality] min_fps = 20"), so an exclusion line says which rule to look up.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING

from study_server.event_log import Kind
from study_server.server.aborts import PAGE_REASONS
from study_server.server.protocol import QualityRules

if TYPE_CHECKING:
    from study_server.evaluation.load import Episode


def rule(rules: QualityRules, key: str) -> str:
    """The rule ``key`` as the protocol writes it, with its value: "[quality] min_fps = 20"."""
    return f"[quality] {key} = {getattr(rules, key):g}"


def episode_exclusion(ep: Episode, rules: QualityRules) -> str:
    """Why ``rules`` leave ``ep`` out ("" = counted)."""
    why = []
    if ep.fps is not None and ep.fps < rules.min_fps:
        why.append(
            f"page drew {ep.fps:.1f} frames/s, fewer than {rules.min_fps:g} "
            f"({rule(rules, 'min_fps')})"
        )
    if ep.rtt_p95_ms is not None and ep.rtt_p95_ms > rules.max_rtt_p95_ms:
        why.append(
            f"round trip p95 {ep.rtt_p95_ms:.0f} ms, more than {rules.max_rtt_p95_ms:g} ms "
            f"({rule(rules, 'max_rtt_p95_ms')})"
        )
    return "; ".join(why)


def apply_rules(episodes: list[Episode], rules: QualityRules) -> list[Episode]:
    """The episodes with ``excluded`` set where a rule leaves them out."""
    return [dataclasses.replace(e, excluded=episode_exclusion(e, rules)) for e in episodes]


@dataclass(frozen=True)
class Connection:
    """How a participant's page held up, from their event log."""

    pid: str
    aborted: dict[str, int]  # episode_aborted reason -> count (the server's reasons too)
    reloads: int  # pages loaded by a reload (browser_connected navigation "reload")
    takeovers: int  # pages let go to another window (browser_detached reason other_window)
    disconnects: int  # pages whose connection closed (browser_detached reason disconnected)

    @property
    def page_aborts(self) -> int:
        """Aborted episodes the participant's page caused."""
        return sum(n for reason, n in self.aborted.items() if reason in PAGE_REASONS)


def connection(pid: str, events: list[dict]) -> Connection:
    def count(kind: str, key: str, value: str) -> int:
        return sum(1 for e in events if e.get("type") == kind and e.get(key) == value)

    aborted = Counter(str(e.get("reason")) for e in events if e.get("type") == Kind.EPISODE_ABORTED)
    return Connection(
        pid,
        dict(sorted(aborted.items())),
        reloads=count("browser_connected", "navigation", "reload"),
        takeovers=count("browser_detached", "reason", "other_window"),
        disconnects=count("browser_detached", "reason", "disconnected"),
    )


def participant_exclusion(
    episodes: list[Episode], conn: Connection, rules: QualityRules
) -> str | None:
    """Why ``rules`` leave the whole participant out (None: they stay)."""
    if conn.page_aborts > rules.max_aborted_episodes:
        by = ", ".join(f"{r} {n}" for r, n in conn.aborted.items() if r in PAGE_REASONS)
        return (
            f"{conn.page_aborts} episodes aborted by the page ({by}), more than the protocol's "
            f"{rules.max_aborted_episodes} ({rule(rules, 'max_aborted_episodes')})"
        )
    left_out = [e for e in episodes if e.excluded]
    if episodes and 100 * len(left_out) / len(episodes) > rules.max_excluded_pct:
        return (
            f"{len(left_out)} of {len(episodes)} episodes left out by the quality rules, more "
            f"than the protocol's {rules.max_excluded_pct:g}% ({rule(rules, 'max_excluded_pct')})"
        )
    return None
