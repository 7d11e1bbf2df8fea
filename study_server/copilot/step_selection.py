"""The original code's checkpoint rule for a copilot pretraining (``OriginalModes.selection =
"mean_step_reward"``; docs/paper.md, item 7).

The original's learning loop (``ave:policies/co_pilot.py``, baselines' ``deepq.learn`` as AvE
changed it) keeps a list ``episode_rewards`` that starts ``[0.0]``; at each env step ``t`` (0,
1, ...) it adds the step's reward (the bonus included) to the last entry (``:241``), appends
``0.0`` when the episode ends (``:244``) and appends ``0.0`` again on every step (``:271``).
After the step's gradient update it checks, when ``t > learning_starts``, the list holds more
than 100 entries and ``t % checkpoint_freq == 0`` (10,000), whether
``round(np.mean(episode_rewards[-101:-1]), 1)`` beats the best so far (``:277,289-296``), and
saves the weights if so; the saved weights are restored at the end (``:298-301``). Each entry is
one step's reward, so a window that holds a +100 success step wins: the rule is close to "a
success in the last 100 steps before the check". ``StepRewardSelection`` is that rule, step for
step, on this project's training loop (``train.run_copilot_episode`` calls ``after_step``).
"""

from __future__ import annotations

import copy

import numpy as np

WINDOW = 100


class StepRewardSelection:
    """The original's checkpoint rule over one pretraining (see the module docstring)."""

    def __init__(self, every: int, learning_starts: int):
        if every < 1:
            raise ValueError(f"checkpoint_every must be at least 1, got {every}")
        self.every, self.learning_starts = every, learning_starts
        self.entries = [0.0]  # the tail of the original's episode_rewards (101 entries at most)
        self.n_entries = 1  # its full length (the "num_episodes > 100" test reads it)
        self.t = 0  # env steps taken: the index of the next step
        self.best: float | None = None
        self.best_step: int | None = None
        self.best_weights: dict | None = None
        self.checks: list[dict] = []

    def after_step(self, reward: float, ended: bool, q_net) -> None:
        """One env step's reward (``ended``: the episode ended at it), after its gradient step;
        ``q_net``'s weights are copied when the check at this step keeps them."""
        self.entries[-1] += reward
        added = 2 if ended else 1
        self.entries.extend([0.0] * added)
        self.n_entries += added
        del self.entries[: -(WINDOW + 1)]
        t, self.t = self.t, self.t + 1
        if t <= self.learning_starts or self.n_entries <= WINDOW or t % self.every:
            return
        mean = float(round(np.mean(self.entries[-(WINDOW + 1) : -1]), 1))
        kept = self.best is None or mean > self.best
        self.checks.append({"step": t, "mean_100_step_reward": mean, "kept": kept})
        if kept:
            self.best, self.best_step = mean, t
            self.best_weights = copy.deepcopy(q_net.state_dict())

    def state(self) -> dict:
        """What a resume file keeps of it (``copilot.resume``)."""
        return {k: copy.deepcopy(v) for k, v in vars(self).items()}

    @classmethod
    def from_state(cls, state: dict) -> StepRewardSelection:
        rule = cls(state["every"], state["learning_starts"])
        vars(rule).update(copy.deepcopy(state))
        return rule

    def manifest(self) -> dict:
        """What the manifest says about the selection."""
        return {
            "method": (
                f"the original's: every {self.every} env steps past {self.learning_starts}, the "
                f"weights whose rounded mean of the last {WINDOW} per-step rewards beat every "
                "earlier check"
            ),
            "checks": self.checks,
            "selected_step": self.best_step,
            "selected_mean_100_step_reward": self.best,
        }
