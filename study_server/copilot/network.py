"""The dueling MLP Q-network of the AvE / Reddy et al. copilot and of the full pilot.

Trunk: two 64-unit tanh layers (orthogonal init, gain sqrt 2, zero bias), as the original's
baselines ``mlp([64, 64])``. Dueling head: 256 ReLU -> one advantage per action and 256 ReLU -> one
value; ``Q = V + A - mean(A)``. The head's hidden layers use the same orthogonal init (gain sqrt 2,
right for ReLU) and the two output layers gain 1, so initial Q-values are O(1).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

TRUNK = 64
HEAD = 256


def _init(layer: nn.Linear, gain: float, generator: torch.Generator | None) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain, generator=generator)
    nn.init.zeros_(layer.bias)
    return layer


class DuelingQNet(nn.Module):
    """``obs_dim`` -> ``n_actions`` Q-values; ``seed`` seeds the init (no global RNG touched)."""

    def __init__(self, obs_dim: int, n_actions: int = 6, seed: int | None = None):
        super().__init__()
        self.obs_dim = obs_dim
        self.n_actions = n_actions
        gen = None if seed is None else torch.Generator().manual_seed(seed)
        g = math.sqrt(2.0)
        self.trunk = nn.Sequential(
            _init(nn.Linear(obs_dim, TRUNK), g, gen), nn.Tanh(),
            _init(nn.Linear(TRUNK, TRUNK), g, gen), nn.Tanh(),
        )  # fmt: skip
        self.advantage = nn.Sequential(
            _init(nn.Linear(TRUNK, HEAD), g, gen), nn.ReLU(),
            _init(nn.Linear(HEAD, n_actions), 1.0, gen),
        )  # fmt: skip
        self.value = nn.Sequential(
            _init(nn.Linear(TRUNK, HEAD), g, gen), nn.ReLU(), _init(nn.Linear(HEAD, 1), 1.0, gen)
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # Functional calls on the layers' own parameters: the same math as calling the
        # Sequentials, without nn.Module.__call__'s per-layer Python overhead (which was about
        # half of a batch-64 forward here).
        t0, t2 = self.trunk[0], self.trunk[2]
        a0, a2 = self.advantage[0], self.advantage[2]
        v0, v2 = self.value[0], self.value[2]
        h = torch.tanh(F.linear(obs, t0.weight, t0.bias))
        h = torch.tanh(F.linear(h, t2.weight, t2.bias))
        adv = F.linear(F.relu(F.linear(h, a0.weight, a0.bias)), a2.weight, a2.bias)
        value = F.linear(F.relu(F.linear(h, v0.weight, v0.bias)), v2.weight, v2.bias)
        return value + adv - adv.mean(dim=-1, keepdim=True)


class QEvaluator:
    """Fast single-observation Q-values for acting (a 50 Hz game loop calls this every step).

    No autograd (``torch.inference_mode``), one preallocated input row reused for every call.
    """

    def __init__(self, net: DuelingQNet):
        self.net = net
        self._row = torch.zeros(1, net.obs_dim)
        self._np_row = self._row.numpy()[0]

    def q_values(self, obs) -> torch.Tensor:
        self._np_row[:] = obs
        with torch.inference_mode():
            return self.net(self._row)[0]

    def greedy(self, obs) -> int:
        return int(self.q_values(obs).argmax())
