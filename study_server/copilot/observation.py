"""The copilot's observation: what the copilot may know, 129 numbers.

- the env's 9-dim observation with index 8 (the pad's x) **masked to 0**: the copilot must infer
  the goal from the pilot's behaviour;
- the pilot's last ``HISTORY = 20`` actions, one-hot (6 each), **newest first**: slot 0 is the
  action the pilot chose at this very step (the human's action at step t enters at step t).

The history is cleared at each episode start (the original never cleared it, so an episode began
with the previous episode's last actions). Slots older than the episode's start are all-zero.
"""

from __future__ import annotations

import numpy as np

from study_server.lander.env import N_ACTIONS, OBS_DIM, PAD_OBS_INDEX

HISTORY = 20
COPILOT_OBS_DIM = OBS_DIM + HISTORY * N_ACTIONS  # 129


class CopilotObservation:
    """Keeps the pilot-action history and builds the 129-dim vector into one reused array."""

    def __init__(self) -> None:
        self._history = np.zeros((HISTORY, N_ACTIONS), dtype=np.float32)
        self._out = np.zeros(COPILOT_OBS_DIM, dtype=np.float32)

    def reset(self) -> None:
        self._history[:] = 0.0

    def push(self, pilot_action: int) -> None:
        """Record the pilot's action of this step as the newest one."""
        if not 0 <= pilot_action < N_ACTIONS:
            raise ValueError(f"pilot action must be in 0..{N_ACTIONS - 1}, got {pilot_action}")
        self._history[1:] = self._history[:-1].copy()
        self._history[0] = 0.0
        self._history[0, pilot_action] = 1.0

    def actions(self) -> list[int | None]:
        """The history as action indices, newest first (None for empty slots)."""
        return [int(row.argmax()) if row.any() else None for row in self._history]

    def build(self, obs: np.ndarray) -> np.ndarray:
        """The 129-dim observation for env observation ``obs`` and the current history.

        Returns a fresh array (callers keep it in replay buffers).
        """
        out = self._out
        out[:OBS_DIM] = obs
        out[PAD_OBS_INDEX] = 0.0
        out[OBS_DIM:] = self._history.reshape(-1)
        return out.copy()

    @staticmethod
    def with_env_obs(copilot_obs: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``copilot_obs`` with its env part replaced by ``obs`` (pad masked), history kept: what
        ``build(obs)`` gives without a new pilot action (for episodes recorded before their final
        copilot observation was kept)."""
        out = np.array(copilot_obs, dtype=np.float32)
        out[:OBS_DIM] = obs
        out[PAD_OBS_INDEX] = 0.0
        return out
