"""One condition's copilot for one participant: its weights, its replay data, its fine-tunes.

A participant flies each copilot condition with a copy of their own, loaded from the protocol's
checkpoint and fine-tuned between that condition's episodes on their transitions only. This
object knows where that copy's weights are now (the protocol's checkpoint, then each fine-tune's),
which recorded episodes its replay buffer holds, and the learner state (target, Adam, update
count, sampler RNG) saved with the latest fine-tune, so that ``copilot()`` brings back exactly the
copilot a session that never stopped would have; ``restore`` rebuilds that knowledge from the
event log. A failed fine-tune is undone with ``discard``: the next ``copilot()`` is the last good
one (the weights of the latest checkpoint that was written, and every transition since).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study_server.copilot.agent import Copilot
from study_server.copilot.episode import ControlSpec, transitions
from study_server.event_log import Kind
from study_server.server.participant_folder import inside
from study_server.server.protocol import ConditionSpec

Arrays = dict[str, np.ndarray]


@dataclass(frozen=True)
class PendingFinetune:
    """A fine-tune due after ``episode_key`` (``steps`` long) of ``condition``."""

    condition: str
    episode_key: str
    steps: int


class ConditionCopilot:
    """This participant's copilot of one condition (see the module docstring)."""

    def __init__(
        self,
        spec: ConditionSpec,
        control: ControlSpec,
        pdir: Path,
        seed: int,
        load_arrays: Callable[[str], Arrays],
    ):
        self.spec, self.control, self.pdir, self.seed = spec, control, pdir, seed
        self._load_arrays = load_arrays  # an episode's recorded arrays, by episode key
        self.checkpoint: Path = spec.checkpoint  # where its weights load from now
        # What those weights must hash to (the protocol may pin its checkpoint's).
        self.expected_sha256: str | None = spec.checkpoint_sha256
        self.learner: Path | None = None  # learner state of the latest fine-tune (None: fresh)
        self.learner_sha256: str | None = None
        self.fed: list[str] = []  # episodes whose transitions its replay buffer holds
        self._copilot: Copilot | None = None

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def loaded(self) -> bool:
        return self._copilot is not None

    def copilot(self) -> Copilot:
        """The copilot, loaded on first use: weights (sha256 checked), replay, learner state."""
        if self._copilot is None:
            copilot = Copilot.load(self.checkpoint, seed=self.seed)
            if self.expected_sha256 is not None and copilot.sha256 != self.expected_sha256:
                raise RuntimeError(
                    f"{self.checkpoint}: sha256 {copilot.sha256} != {self.expected_sha256} recorded"
                )
            for key in self.fed:
                _feed(copilot, self._load_arrays(key))
            if self.learner is not None:
                copilot.load_learner(self.learner, self.learner_sha256)
            self._copilot = copilot
        return self._copilot

    def feed(self, episode_key: str, arrays: Arrays) -> None:
        """Add an episode just played to the replay buffer (the same path as on resume)."""
        _feed(self.copilot(), arrays)
        self.fed.append(episode_key)

    def discard(self) -> None:
        """Forget the copilot in memory; the next ``copilot()`` reloads the last good one."""
        self._copilot = None

    def finetune(self, pending: PendingFinetune) -> dict:
        """Fine-tune on the replay buffer, save weights and learner state; returns the
        ``finetune`` event's fields."""
        copilot = self.copilot()
        before = copilot.sha256
        stats = copilot.finetune(n_updates=pending.steps, time_budget_s=self.spec.finetune_budget_s)
        rel = Path("checkpoints") / f"{self.name}_{pending.episode_key}.pt"
        path = inside(self.pdir, rel)
        path.parent.mkdir(exist_ok=True)
        sha = copilot.save(path)
        learner_rel = rel.with_suffix(".learner.pt")
        learner_sha = copilot.save_learner(inside(self.pdir, learner_rel))
        self.checkpoint, self.expected_sha256 = path, sha
        self.learner, self.learner_sha256 = inside(self.pdir, learner_rel), learner_sha
        return {
            "condition": self.name,
            "episode_key": pending.episode_key,
            "updates": stats["updates"],
            "requested_updates": pending.steps,
            "seconds": stats["seconds"],
            "loss": stats["loss"],
            "buffer": len(copilot.learner.buffer),
            "checkpoint": str(rel),
            "checkpoint_sha256": sha,
            "previous_sha256": before,
            "learner_state": str(learner_rel),
            "learner_state_sha256": learner_sha,
        }

    def restore(self, events: list[dict]) -> PendingFinetune | None:
        """Where this copilot stood in a previous run's ``events``; returns the fine-tune that
        run did not finish (None if none was due)."""
        for e in events:
            if e.get("condition") != self.name:
                continue
            # The weights it has now: those of its latest fine-tune, or those its latest episode
            # ran with; a checkpoint file changed since then is refused at load.
            if e.get("type") == Kind.FINETUNE:
                self.checkpoint = inside(self.pdir, e["checkpoint"])
                self.expected_sha256 = e["checkpoint_sha256"]
                # Folders written before learner states existed resume with a fresh Adam.
                learner = e.get("learner_state")
                self.learner = inside(self.pdir, learner) if learner else None
                self.learner_sha256 = e.get("learner_state_sha256")
            elif e.get("type") == Kind.EPISODE_START:
                self.expected_sha256 = e.get("copilot_sha256")
        if not self.spec.finetune:
            return None
        played = [
            e
            for e in events
            if e.get("type") == Kind.EPISODE_END and e.get("condition") == self.name
        ]
        self.fed = [e["episode_key"] for e in played]
        tuned = {
            e["episode_key"]
            for e in events
            if e.get("type") == Kind.FINETUNE and e.get("condition") == self.name
        }
        if played and played[-1]["episode_key"] not in tuned:
            last = played[-1]
            return PendingFinetune(self.name, last["episode_key"], int(last["steps"]))
        return None


def _feed(copilot: Copilot, arrays: Arrays) -> None:
    for t in transitions(arrays):
        copilot.add_transition(*t)
