"""``Copilot``: the object the study server and the simulations act, train and save with.

One ``Copilot`` = a dueling Q-network acting through control sharing on the 129-dim copilot
observation, plus the DQN learner (target network, Adam, replay) that trains it.

Call order per env step (the pilot is queried once, before the copilot):
``a_p = pilot.act(obs)``; ``a = copilot.act(obs, a_p, alpha)``; ``env.step(a)``. ``act`` pushes
``a_p`` into the history first, so ``observation()`` at step t holds the pilot's step-t action.
A transition for step t therefore needs the step t+1 observation, which exists only after the
pilot's step t+1 action: add it after the next ``act`` (or, at the episode's last step, with
``observation_for(final_obs)``, which uses the history as it is). ``train.run_copilot_episode``
does exactly this.

Fine-tuning (the human study): ``Copilot.load`` really loads the pretrained weights (the
original's loader re-initialised them), the target network starts as a copy of them, and the
replay buffer starts empty, so it holds only this participant's transitions. Adam starts fresh
(its moments belong to the pretraining data). After that, a fine-tuned copilot saved with
``save_learner`` and brought back by ``load`` + the same transitions + ``load_learner``
continues training bit for bit as if it had never stopped (what a server restart needs).
``finetune`` trains once the buffer holds one batch (``finetune_learning_starts = batch_size =
32``), not after 1000 steps as pretraining does: the 1000-step warm-up exists to give a *random*
network something to fit, while a pretrained one can learn from the first episode, and a
participant's first episode may be well under 1000 (or even 500) steps. Not thread-safe: do
not ``act`` while ``finetune`` runs (the study runs it between episodes).
"""

from __future__ import annotations

import os
import time

import numpy as np

from study_server.copilot.checkpoint import (
    load_learner_state,
    load_qnet,
    qnet_bytes,
    save_learner_state,
    save_qnet,
    sha256_bytes,
)
from study_server.copilot.dqn import DQNConfig, DQNLearner
from study_server.copilot.network import DuelingQNet, QEvaluator
from study_server.copilot.observation import COPILOT_OBS_DIM, CopilotObservation
from study_server.copilot.sharing import share_control
from study_server.lander.env import N_ACTIONS


class Copilot:
    """A control-sharing DQN copilot; see the module docstring for the call protocol."""

    def __init__(
        self,
        seed: int,
        dqn: DQNConfig | None = None,
        net: DuelingQNet | None = None,
        finetune_learning_starts: int | None = None,
    ):
        self.dqn_cfg = dqn or DQNConfig()
        self.learner = DQNLearner(COPILOT_OBS_DIM, N_ACTIONS, self.dqn_cfg, seed=seed)
        if net is not None:
            if net.obs_dim != COPILOT_OBS_DIM or net.n_actions != N_ACTIONS:
                raise ValueError(
                    f"copilot network must be {COPILOT_OBS_DIM} -> {N_ACTIONS}, "
                    f"got {net.obs_dim} -> {net.n_actions}"
                )
            self.learner.q.load_state_dict(net.state_dict())
            self.learner.sync_target()
        if finetune_learning_starts is None:
            finetune_learning_starts = self.dqn_cfg.batch_size
        self.finetune_learning_starts = finetune_learning_starts
        self.policy = QEvaluator(self.learner.q)
        self.history = CopilotObservation()
        self._obs129: np.ndarray | None = None
        self._sha256: str | None = None
        self.last_q: np.ndarray | None = None  # Q-values of the last act (for logging)

    # ---- weights ----
    @classmethod
    def load(cls, path: str | os.PathLike, seed: int, dqn: DQNConfig | None = None) -> Copilot:
        """The copilot saved at ``path`` (weights really loaded), with a fresh replay buffer."""
        net, digest = load_qnet(path)
        copilot = cls(seed=seed, dqn=dqn, net=net)
        copilot._sha256 = digest
        return copilot

    @property
    def sha256(self) -> str:
        """sha256 of the checkpoint bytes of the weights it acts with now (= the saved file's)."""
        if self._sha256 is None:
            self._sha256 = sha256_bytes(qnet_bytes(self.learner.q))
        return self._sha256

    def save(self, path: str | os.PathLike, manifest: dict | None = None) -> str:
        """Atomically write the weights (+ optional manifest); returns the file's sha256."""
        digest = save_qnet(path, self.learner.q, manifest)
        self._sha256 = digest
        return digest

    def save_learner(self, path: str | os.PathLike) -> str:
        """Atomically write the training state beside the weights; returns the file's sha256."""
        return save_learner_state(path, self.learner.training_state())

    def load_learner(self, path: str | os.PathLike, expected_sha256: str | None = None) -> None:
        """Restore target, Adam, update count and sampler saved by ``save_learner``."""
        self.learner.load_training_state(load_learner_state(path, expected_sha256))

    # ---- acting ----
    def reset_episode(self, clear_history: bool = True) -> None:
        """A new episode; ``clear_history=False`` keeps the pilot-action history (the original's
        training, ``OriginalModes.history_reset``)."""
        if clear_history:
            self.history.reset()
        self._obs129 = None

    def act(
        self, obs: np.ndarray, pilot_action: int, alpha: float, history_action: int | None = None
    ) -> int:
        """Push the pilot's action of this step, then share control; returns the executed action.
        ``history_action``: push this one instead (the original's training pushed another query
        of the pilot, ``OriginalModes.history_source``); control sharing still gets
        ``pilot_action``."""
        self.history.push(int(pilot_action if history_action is None else history_action))
        self._obs129 = self.history.build(obs)
        q = self.policy.q_array(self._obs129)
        self.last_q = q
        return share_control(q, int(pilot_action), alpha)

    def observation(self) -> np.ndarray:
        """The 129-dim observation the last ``act`` used."""
        if self._obs129 is None:
            raise RuntimeError("observation() before the first act() of the episode")
        return self._obs129

    def observation_for(self, obs: np.ndarray) -> np.ndarray:
        """The 129-dim observation of ``obs`` with the history as it is (no new pilot action)."""
        return self.history.build(obs)

    # ---- learning ----
    def add_transition(self, obs129, action: int, reward: float, next_obs129, done: bool) -> None:
        """Store a transition; ``done`` = terminated (a timeout still bootstraps)."""
        self.learner.buffer.add(obs129, int(action), float(reward), next_obs129, bool(done))

    def train_step(self) -> float:
        """One gradient step (the caller decides when learning starts)."""
        self._sha256 = None
        return self.learner.update()

    def finetune(self, n_updates: int, time_budget_s: float) -> dict:
        """Up to ``n_updates`` gradient steps within ``time_budget_s`` seconds on the buffer.

        Returns ``{"updates": k, "seconds": t, "loss": mean loss or None}``; ``k`` is 0 while the
        buffer holds fewer than ``finetune_learning_starts`` transitions.
        """
        t0 = time.perf_counter()
        losses: list[float] = []
        if len(self.learner.buffer) >= max(self.finetune_learning_starts, 1):
            deadline = t0 + time_budget_s
            while len(losses) < n_updates and time.perf_counter() < deadline:
                losses.append(self.train_step())
        return {
            "updates": len(losses),
            "seconds": time.perf_counter() - t0,
            "loss": float(np.mean(losses)) if losses else None,
        }
