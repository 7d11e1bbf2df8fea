"""Uniform replay with storage preallocated once (no per-step allocation when adding or sampling).

Storage is laid out for the learner: each row holds ``obs`` and ``next_obs`` side by side, and
the discount ``gamma * (1 - done)`` is stored instead of ``done``. A batch is then two
``index_select`` calls and one copy into preallocated batch tensors: ``obs_pair`` (rows 0..B-1
the obs, rows B..2B-1 the next obs, for one forward of 2B rows), actions as a (B, 1) column for
``gather``, rewards and discounts for one ``addcmul`` making the TD target.
"""

from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    """A ring buffer of ``(obs, action, reward, next_obs, done)``; ``done`` = terminated."""

    def __init__(
        self, capacity: int, obs_dim: int, batch_size: int, seed: int, gamma: float = 0.99
    ):
        self.capacity = capacity
        self.obs_dim = obs_dim
        self.batch_size = batch_size
        self.gamma = gamma
        d = obs_dim
        # Columns: obs (d) | next_obs (d) | reward | discount = gamma * (1 - done).
        self.data = torch.zeros(capacity, 2 * d + 2)
        self.actions = torch.zeros(capacity, 1, dtype=torch.long)
        # numpy views share memory with the tensors: adding a transition is plain array copies.
        self._np = self.data.numpy()
        self._np_actions = self.actions.numpy()
        self.pos = 0
        self.size = 0
        self.rng = np.random.default_rng(seed)
        b = batch_size
        self._idx = torch.zeros(b, dtype=torch.long)
        self._np_idx = self._idx.numpy()
        self._batch = torch.zeros(b, 2 * d + 2)
        self.obs_pair = torch.zeros(2 * b, d)
        self.b_actions = torch.zeros(b, 1, dtype=torch.long)
        # Views of the batch (no copies): obs and next_obs as (2, B, d), reward, discount.
        self._pair_view = self._batch[:, : 2 * d].view(b, 2, d).transpose(0, 1)
        self._obs_pair_3d = self.obs_pair.view(2, b, d)
        self.b_rewards = self._batch[:, 2 * d]
        self.b_discounts = self._batch[:, 2 * d + 1]

    def __len__(self) -> int:
        return self.size

    @property
    def obs(self) -> torch.Tensor:
        return self.data[:, : self.obs_dim]

    @property
    def next_obs(self) -> torch.Tensor:
        return self.data[:, self.obs_dim : 2 * self.obs_dim]

    @property
    def rewards(self) -> torch.Tensor:
        return self.data[:, 2 * self.obs_dim]

    @property
    def dones(self) -> torch.Tensor:
        return (self.data[:, 2 * self.obs_dim + 1] == 0).float()

    def add(self, obs, action: int, reward: float, next_obs, done: bool) -> None:
        i, d = self.pos, self.obs_dim
        row = self._np[i]
        row[:d] = obs
        row[d : 2 * d] = next_obs
        row[2 * d] = reward
        row[2 * d + 1] = 0.0 if done else self.gamma
        self._np_actions[i, 0] = action
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def clear(self) -> None:
        self.pos = 0
        self.size = 0

    def sample(self):
        """Fill and return the preallocated batch: ``(obs_pair, actions, rewards, discounts)``.

        ``actions`` is a (B, 1) column; ``discounts`` is ``gamma * (1 - done)``.
        """
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        self._np_idx[:] = self.rng.integers(0, self.size, size=self.batch_size)
        torch.index_select(self.data, 0, self._idx, out=self._batch)
        torch.index_select(self.actions, 0, self._idx, out=self.b_actions)
        self._obs_pair_3d.copy_(self._pair_view)
        return self.obs_pair, self.b_actions, self.b_rewards, self.b_discounts
