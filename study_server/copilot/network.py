"""The dueling MLP Q-network of the AvE / Reddy et al. copilot and of the full pilot.

Trunk: two 64-unit tanh layers (orthogonal init, gain sqrt 2, zero bias), as the original's
baselines ``mlp([64, 64])``. Dueling head: 256 ReLU -> one advantage per action and 256 ReLU -> one
value; ``Q = V + A - mean(A)``. The head's hidden layers use the same orthogonal init (gain sqrt 2,
right for ReLU) and the two output layers gain 1, so initial Q-values are O(1).

``DuelingQNet`` is the module and its state dict the checkpoint format; ``DuelingForward`` runs
the same forward pass, bit for bit, over preallocated buffers (no autograd, no module dispatch),
for acting (``QEvaluator``: 0.03 ms a call against 0.07 ms for the module forward, measured in
``bench``) and for the learner's hand-written update (``dqn._UpdatePass``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from study_server.copilot import native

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


class DuelingForward:
    """``DuelingQNet``'s forward pass on fixed input tensors, through preallocated buffers.

    ``nets`` holds one or more networks' 12 parameter tensors each, in ``parameters()`` order
    (detached views: the weights are read where they live, so in-place updates are seen), and
    ``inputs`` the (preallocated) input rows of each; ``run()`` reads whatever they hold now.
    Each layer is one ``torch.addmm(bias, x, W.t(), out=...)`` per network, then one in-place
    activation over the rows of all of them: the networks' activations are stacked in one buffer
    per layer, and the advantage and value hidden layers sit side by side in one (``hidden``), so
    one elementwise op serves them all. These are the kernels ``F.linear`` / ``torch.tanh`` /
    ``F.relu`` / ``mean`` run in ``DuelingQNet.forward``, so the Q-values are bit for bit the
    module's, without its per-call allocations and module dispatch. After ``run`` the buffers hold
    the activations (the learner's hand-written backward pass reads them): ``h1``, ``h2``
    (trunk), ``ha``, ``hv`` (advantage and value hidden layers, views of ``hidden``), ``adv``,
    ``val``, ``q``; network i's rows of each are ``rows_of(i)``.
    """

    def __init__(self, nets: list[list[torch.Tensor]], inputs: list[torch.Tensor]):
        if len(nets) != len(inputs) or any(len(p) != 12 for p in nets):
            raise ValueError("one input per network, 12 parameter tensors per network")
        w1, _, w2, _, wa1, _, wa2, _, wv1, _, _, _ = nets[0]
        n_actions, head = wa2.shape[0], wa1.shape[0]
        rows = [x.shape[0] for x in inputs]
        starts = [sum(rows[:i]) for i in range(len(rows) + 1)]
        self._slices = [slice(a, b) for a, b in zip(starts[:-1], starts[1:], strict=True)]
        total = starts[-1]
        z = torch.zeros
        self.h1, self.h2 = z(total, w1.shape[0]), z(total, w2.shape[0])
        # Separate contiguous buffers (not one side by side): MKL's result for a matmul can
        # depend on its operands' row strides (measured on an AMD EPYC), and autograd's
        # activations are contiguous.
        self.ha, self.hv = z(total, head), z(total, wv1.shape[0])
        self.adv, self.val = z(total, n_actions), z(total, 1)
        self.q = z(total, n_actions)
        self.run_python = self._compile(nets, inputs)
        # The same calls as one C++ call where it can be built (copilot/native.py), else these.
        module = native.load()
        if module is None:
            self.run = self.run_python
        else:
            layers = [t for layer in self.layers for net in layer for t in net]
            buffers = [self.h1, self.h2, self.ha, self.hv, self.adv, self.val, self.q,
                       self.mean, self.n_actions]  # fmt: skip
            self.run = module.Forward(layers, buffers).run

    def rows_of(self, i: int) -> slice:
        return self._slices[i]

    def _compile(self, nets, inputs):
        """``run()``: the pass as one closure over its tensors (no attribute look-ups per call:
        at ~20 ops for two networks, Python's share of the time is worth cutting)."""
        # Per layer, in the order they run, (parameter layer, its input rows: None = the
        # network's input); parameter layers in parameters() order: t0, t2, a0, a2, v0, v2.
        order = ((0, None), (1, self.h1), (2, self.h2), (4, self.h2), (3, self.ha), (5, self.hv))
        outs = (self.h1, self.h2, self.ha, self.adv, self.hv, self.val)  # by parameter layer
        per_layer = [
            tuple(
                (p[2 * layer + 1], p[2 * layer].t(), x if src is None else src[sl],
                 outs[layer][sl])
                for p, x, sl in zip(nets, inputs, self._slices, strict=True)
            )
            for layer, src in order
        ]  # fmt: skip
        l1, l2, la, lv, la2, lv2 = per_layer
        h1, h2, ha, hv, adv, val, q = self.h1, self.h2, self.ha, self.hv, self.adv, self.val, self.q
        mean = torch.zeros(q.shape[0], 1)
        # A 0-dim divisor: dividing by a tensor skips wrapping a Python number on every call
        # (the same IEEE division as ``mean``'s sum / n).
        n_actions = torch.tensor(float(q.shape[1]))
        # What the learner's C++ pass (copilot/native.py) runs the same calls on: per layer in
        # run order, per network, (bias, W^T, input rows, output rows).
        self.layers, self.mean, self.n_actions = per_layer, mean, n_actions
        addmm, tanh, relu_, div, add, sub, rsum = (
            torch.addmm, torch.tanh, torch.relu_, torch.div, torch.add, torch.sub, torch.sum
        )  # fmt: skip

        def run() -> torch.Tensor:
            """Q-values of each network's inputs (into ``q``, which it returns)."""
            for b, wt, x, out in l1:
                addmm(b, x, wt, out=out)
            tanh(h1, out=h1)
            for b, wt, x, out in l2:
                addmm(b, x, wt, out=out)
            tanh(h2, out=h2)
            for b, wt, x, out in la:
                addmm(b, x, wt, out=out)
            for b, wt, x, out in lv:
                addmm(b, x, wt, out=out)
            relu_(ha)
            relu_(hv)
            for b, wt, x, out in la2:
                addmm(b, x, wt, out=out)
            for b, wt, x, out in lv2:
                addmm(b, x, wt, out=out)
            # Q = V + A - mean(A), in the module's order: (V + A) - sum(A) / n.
            div(rsum(adv, -1, keepdim=True, out=mean), n_actions, out=mean)
            return sub(add(val, adv, out=q), mean, out=q)

        return run


class QEvaluator:
    """Fast single-observation Q-values for acting (a 50 Hz game loop calls this every step).

    One preallocated input row and a ``DuelingForward`` of one row over the network's own
    parameter tensors: the same Q-values, bit for bit, as ``net(obs[None])[0]``. ``load_state_dict``
    copies into those tensors and is seen at once; if the parameters are replaced
    (``flatten_parameters`` moves them into one flat tensor, ``load_state_dict(assign=True)``
    swaps them), the next call notices it on the first layer's weight and binds the new ones.
    """

    def __init__(self, net: DuelingQNet):
        self.net = net
        self._row = torch.zeros(1, net.obs_dim)
        self._np_row = self._row.numpy()[0]
        self._bind()

    def _bind(self) -> None:
        self._first_layer = self.net.trunk[0]._parameters
        params = [p.detach() for p in self.net.parameters()]
        self._forward = DuelingForward([params], [self._row]).run
        self._bound = self._first_layer["weight"].data_ptr()

    def _q_row(self, obs) -> torch.Tensor:
        if self._first_layer["weight"].data_ptr() != self._bound:
            self._bind()
        self._np_row[:] = obs
        return self._forward()[0]

    def q_values(self, obs) -> torch.Tensor:
        """The Q-values of ``obs``: a fresh tensor (callers may keep it)."""
        return self._q_row(obs).clone()

    def q_array(self, obs) -> np.ndarray:
        """The same Q-values as a fresh numpy array (copied by numpy: no torch op, whose binding
        would hand the GIL away and wait to take it back)."""
        return self._q_row(obs).numpy().copy()

    def greedy(self, obs) -> int:
        return int(self._q_row(obs).argmax())
