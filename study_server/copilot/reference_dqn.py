"""The reference double-DQN update: the learner's math written the plain way, cleanrl ``dqn.py``
style (module forwards, a Huber loss, ``loss.backward()``, the norm clip, Adam, a hard target
copy), to read and to hold the fast update to.

The fast update (``dqn.DQNLearner.update``: a hand-written backward pass, one C++ call where
``native.py`` can build it) is held to this one bit for bit over 1000 updates
(tests/test_dqn_fast.py), and ``study-server bench --sections dqn`` times the two side by side.

Contract: ``ReferenceDQN.update(batch)``, from the networks, optimizer state and batch the learner
has, returns the loss ``DQNLearner.update`` returns and leaves the same weights, Adam moments and
target network, to the last bit. For that, two details of the float recipe are the learner's
rather than the stock ones, because DQN training grows a one-ulp difference to ~1e-2 relative
within a few hundred updates (an argmax or a Huber branch flips): Adam is torch's fused kernel over
all the parameters as one flat tensor (the kernel rounds a tensor's tail elements differently from
its vectorised body, so per-layer Adam moves a few weights by an ulp), and the clip coefficient is
computed in double (``clip_grad_norm_`` computes it in float32). Everything else is stock.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from study_server.copilot.dqn import DQNConfig, DQNLearner
from study_server.copilot.network import DuelingQNet


def q_values(net: DuelingQNet, x: torch.Tensor) -> torch.Tensor:
    """The dueling network's Q-values, each part called as a module: V(h) + A(h) - mean A(h)."""
    h = net.trunk(x)
    adv = net.advantage(h)
    return net.value(h) + adv - adv.mean(dim=1, keepdim=True)


def td_loss(q: DuelingQNet, target: DuelingQNet, batch, batch_size: int) -> torch.Tensor:
    """Double-DQN Huber loss of a replay batch (``ReplayBuffer.sample``: observations then next
    observations, actions, rewards, discounts): online(s) with gradient, online(s') picks a',
    target(s') rates it, the TD target ``r + discount * Q'`` formed as the learner forms it."""
    obs_pair, actions, rewards, discounts = batch
    q_sa = q_values(q, obs_pair[:batch_size]).gather(1, actions)
    with torch.no_grad():
        next_actions = q_values(q, obs_pair[batch_size:]).argmax(dim=1, keepdim=True)
        next_q = q_values(target, obs_pair[batch_size:]).gather(1, next_actions)
        y = torch.addcmul(rewards.unsqueeze(1), discounts.unsqueeze(1), next_q)
    return F.smooth_l1_loss(q_sa, y)


class ReferenceDQN:
    """One double-DQN learner's update by autograd. It takes over ``q`` (its parameters become
    views of one flat parameter, for the fused Adam) and ``target``."""

    def __init__(self, q: DuelingQNet, target: DuelingQNet, cfg: DQNConfig):
        self.cfg, self.q, self.target = cfg, q, target
        self.params = list(q.parameters())
        self.flat = torch.nn.Parameter(torch.cat([p.detach().reshape(-1) for p in self.params]))
        offset = 0
        for p in self.params:  # the module's parameters become views of the flat one
            p.data = self.flat.data[offset : offset + p.numel()].view_as(p)
            offset += p.numel()
        self.optimizer = torch.optim.Adam([self.flat], lr=cfg.lr, fused=True)
        self.n_updates, self.clipped = 0, 0

    @classmethod
    def copy_of(cls, learner: DQNLearner) -> ReferenceDQN:
        """A reference with copies of ``learner``'s networks (and a fresh Adam, as a new
        learner has)."""
        d, n = learner.q.obs_dim, learner.q.n_actions
        q, target = DuelingQNet(d, n), DuelingQNet(d, n)
        q.load_state_dict(learner.q.state_dict())
        target.load_state_dict(learner.target.state_dict())
        return cls(q, target, learner.cfg)

    def update(self, batch) -> float:
        """One gradient step on ``batch``; its loss."""
        for p in self.params:
            p.grad = None
        loss = td_loss(self.q, self.target, batch, self.cfg.batch_size)
        loss.backward()
        self.flat.grad = torch.cat([p.grad.reshape(-1) for p in self.params])
        norm = float(torch.linalg.vector_norm(self.flat.grad))
        if norm > self.cfg.max_grad_norm:  # grad *= min(max / (norm + 1e-6), 1), in double
            self.flat.grad.mul_(self.cfg.max_grad_norm / (norm + 1e-6))
            self.clipped += 1
        self.optimizer.step()
        self.n_updates += 1
        if self.n_updates % self.cfg.target_update_every == 0:
            self.target.load_state_dict(self.q.state_dict())
        return loss.item()
