"""A participant's episode plan: practice, then one block per condition in their order.

Every episode's seeds derive from the participant's own (``participant.json``) and the episode's
place in the plan, so an episode replayed after a crash or an abort is the same episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from study_server.server.protocol import Protocol
from study_server.server.storage import ParticipantRecord


@dataclass(frozen=True)
class Slot:
    """One episode of the plan (any number of attempts share it)."""

    index: int  # position in the plan
    block: int  # 0 practice, 1.. copilot blocks
    episode: int  # 1-based within the block
    episodes: int
    max_steps: int
    condition: str | None  # None = practice (solo)
    label: str | None

    def key(self, attempt: int) -> str:
        return f"b{self.block}e{self.episode:02d}a{attempt}"

    @property
    def ends_block(self) -> bool:
        return self.episode == self.episodes


def episode_plan(protocol: Protocol, record: ParticipantRecord) -> tuple[Slot, ...]:
    """Practice, then one block per condition in the participant's order."""
    slots: list[Slot] = []
    blocks = [(protocol.practice, None)] + [(protocol.condition_block, c) for c in record.order]
    for b, (spec, cond) in enumerate(blocks):
        label = record.labels[cond] if cond is not None else None
        for e in range(1, spec.episodes + 1):
            slots.append(Slot(len(slots), b, e, spec.episodes, spec.max_steps, cond, label))
    return tuple(slots)


def derive_seed(base: int, *key: int) -> int:
    """An independent 32-bit seed for ``key`` (e.g. block, episode) from a participant seed."""
    return int(np.random.SeedSequence(entropy=base, spawn_key=key).generate_state(1)[0])
