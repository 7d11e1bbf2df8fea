"""The double-DQN learner shared by the full pilot and the copilots (cleanrl ``dqn.py`` style).

Hyperparameters are those of the original (baselines ``deepq`` as configured by Reddy et al. and
AvE): Adam lr 1e-3, gamma 0.99, replay 50k, batch 32, one update per env step after 1000 steps,
hard target update every 500 updates, double DQN, Huber loss (delta 1), gradient-norm clip 10.

Where the time of one update goes, and what this module does about it (``study-server bench
--sections dqn`` measures it against a plain cleanrl-style update, side by side):
- threads: with batch 32 the matmuls are tiny and intra-op threads cost more in synchronisation
  than they win (on a loaded machine a 2-thread update can take 100x longer, spinning against
  other processes); callers set ``torch.set_num_threads(1)``.
- tensors made per step: the replay fills preallocated batch tensors by ``index_select``.
- three forward passes (online(s), online(s'), target(s')): online(s) and online(s') run as one
  forward of 2B rows; target(s') runs under ``no_grad``; the network's forward calls
  ``F.linear`` on its layers' parameters directly (no per-layer ``Module.__call__`` overhead).
- per-parameter-tensor ops: the parameters and gradients live in one flat tensor each
  (``flatten_parameters``), so zeroing the gradients, clipping their norm, the Adam step
  (``fused=True``, one kernel) and the target copy are one op each, not one per tensor.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F

from study_server.copilot.network import DuelingQNet
from study_server.copilot.replay import ReplayBuffer


@dataclass
class DQNConfig:
    """DQN hyperparameters (defaults: the original's)."""

    lr: float = 1e-3
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount factor."""
    buffer_size: int = 50_000
    """Replay capacity (transitions)."""
    batch_size: int = 32
    """Transitions per gradient step."""
    learning_starts: int = 1000
    """Env steps before the first gradient step (fills the buffer with something to learn from)."""
    target_update_every: int = 500
    """Hard copy of the online network into the target network every this many updates."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip."""

    def to_dict(self) -> dict:
        return asdict(self)


def flatten_parameters(module: torch.nn.Module) -> tuple[torch.nn.Parameter, torch.Tensor]:
    """Move ``module``'s parameters (and gradients) into one flat tensor each, as views.

    Returns ``(flat, flat_grad)``: ``flat`` is a Parameter sharing storage with every parameter,
    ``flat_grad`` is ``flat.grad`` and shares storage with every parameter's ``.grad`` (autograd
    accumulates into an existing ``.grad`` in place). Zeroing, norm clipping, Adam and the target
    copy then each run as one op over ~50k numbers instead of one op per parameter tensor.
    ``state_dict`` / ``load_state_dict`` work as before (they read and copy into the views).
    """
    params = list(module.parameters())
    n = sum(p.numel() for p in params)
    flat_data, flat_grad = torch.zeros(n), torch.zeros(n)
    offset = 0
    for p in params:
        k = p.numel()
        flat_data[offset : offset + k].copy_(p.data.reshape(-1))
        p.data = flat_data[offset : offset + k].view_as(p)
        p.grad = flat_grad[offset : offset + k].view_as(p)
        offset += k
    flat = torch.nn.Parameter(flat_data)  # shares flat_data's storage
    flat.grad = flat_grad
    return flat, flat_grad


class DQNLearner:
    """Online + target dueling networks, an Adam optimizer and a replay buffer."""

    def __init__(self, obs_dim: int, n_actions: int, cfg: DQNConfig, seed: int):
        self.cfg = cfg
        self.q = DuelingQNet(obs_dim, n_actions, seed=seed)
        self.target = DuelingQNet(obs_dim, n_actions)
        self.target.load_state_dict(self.q.state_dict())
        self.target.requires_grad_(False)
        self._flat, self._flat_grad = flatten_parameters(self.q)
        self._flat_target, _ = flatten_parameters(self.target)
        # One fused Adam kernel over the flat parameter: the same math as Adam over the layers.
        self.optimizer = torch.optim.Adam([self._flat], lr=cfg.lr, fused=True)
        self.buffer = ReplayBuffer(
            cfg.buffer_size, obs_dim, cfg.batch_size, seed=seed + 1, gamma=cfg.gamma
        )
        self.n_updates = 0

    def training_state(self) -> dict:
        """What training needs, beyond the online weights and the buffer's contents, to go on
        exactly as if never stopped: target weights, Adam's moments, the update count (it times
        the target copies) and the batch sampler's RNG."""
        return {
            "target": self._flat_target.detach().clone(),
            "optimizer": self.optimizer.state_dict(),
            "n_updates": self.n_updates,
            "sampler": json.dumps(self.buffer.rng.bit_generator.state),
        }

    def load_training_state(self, state: dict) -> None:
        """Undo ``training_state``; the online weights and the buffer are loaded separately."""
        with torch.no_grad():
            self._flat_target.copy_(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.n_updates = int(state["n_updates"])
        self.buffer.rng.bit_generator.state = json.loads(state["sampler"])

    def sync_target(self) -> None:
        with torch.no_grad():
            self._flat_target.copy_(self._flat)

    def update(self) -> float:
        """One double-DQN gradient step on a uniform batch; returns the TD (Huber) loss."""
        b = self.cfg.batch_size
        obs_pair, actions, rewards, discounts = self.buffer.sample()  # discount = gamma (1 - done)
        q_pair = self.q(obs_pair)  # online(s) and online(s') in one forward of 2B rows
        q_sa = q_pair[:b].gather(1, actions)  # (B, 1)
        with torch.no_grad():
            next_actions = q_pair[b:].argmax(dim=1, keepdim=True)  # double DQN: online picks a'
            next_q = self.target(obs_pair[b:]).gather(1, next_actions)  # the target rates it
            td_target = torch.addcmul(rewards.unsqueeze(1), discounts.unsqueeze(1), next_q)
        loss = F.smooth_l1_loss(q_sa, td_target)  # Huber, delta 1
        self._flat_grad.zero_()  # never set_to_none: the layers' .grad are views of it
        loss.backward()
        # clip_grad_norm_(max_norm) over the one flat gradient: the same scaling, done only when
        # it changes something (the norm is a CPU tensor, so float() costs no device sync).
        norm = float(torch.linalg.vector_norm(self._flat_grad))
        if norm > self.cfg.max_grad_norm:
            self._flat_grad.mul_(self.cfg.max_grad_norm / (norm + 1e-6))
        self.optimizer.step()
        self.n_updates += 1
        if self.n_updates % self.cfg.target_update_every == 0:
            self.sync_target()
        return loss.item()
