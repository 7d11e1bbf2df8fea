"""The double-DQN learner shared by the full pilot and the copilots (cleanrl ``dqn.py`` style).

Hyperparameters are those of the original (baselines ``deepq`` as configured by Reddy et al. and
AvE): Adam lr 1e-3, gamma 0.99, replay 50k, batch 32, one update per env step after 1000 steps,
hard target update every 500 updates, double DQN, Huber loss (delta 1), gradient-norm clip 10.

Contract: ``DQNLearner.update`` is bit for bit the reference update (``copilot/reference_dqn.py``:
module forwards and autograd): the same loss, weights, Adam moments and saved states
(tests/test_dqn_fast.py), so trainings and shipped checkpoints reproduce exactly. That is a
constraint, not a nicety: DQN training grows a one-ulp difference to ~1e-2 relative within a few
hundred updates, so any change of rounding (fused kernels, a float32 clip coefficient, per-layer
Adam) changes every trained copilot.

How it is fast while equal: ``_UpdatePass`` writes the backward pass out by hand, the very kernels
autograd runs (``mm``, ``sum``, ``tanh_backward``, ``threshold_backward``,
``smooth_l1_loss_backward``) on the same shapes and memory layout as autograd's (on some CPUs
MKL's last bit depends on its operands' alignment, so misaligned gradient slots go through
aligned scratch buffers), into preallocated buffers; parameters and gradients live in one flat
tensor each (``flatten_parameters``), so the clip, Adam (torch's fused kernel on the optimizer's
own state) and the target copy are one op each; and ``copilot/native.py`` runs the whole pass as
one C++ call where g++ and ninja are (else one warning and the Python pass, the same bits).
Callers set ``torch.set_num_threads(1)``: batch-32 matmuls lose more to intra-op
synchronisation than they gain. What was measured and tried on the way, and the figures:
``bench/results.md`` ("dqn: how the update was made fast"); ``study-server bench --sections
dqn`` measures it against the reference.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import torch

from study_server.copilot import native
from study_server.copilot.network import DuelingForward, DuelingQNet
from study_server.copilot.replay import ReplayBuffer

# The backward kernels autograd runs for tanh, relu and the Huber loss (no Python names but these).
_TANH_BACKWARD = torch.ops.aten.tanh_backward.grad_input
_RELU_BACKWARD = torch.ops.aten.threshold_backward.grad_input
_HUBER = torch._C._nn.smooth_l1_loss
_HUBER_BACKWARD = torch.ops.aten.smooth_l1_loss_backward.grad_input
_MEAN = 1  # the reduction enum of "mean" (torch.nn._reduction.get_enum("mean"))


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
    accumulates into an existing ``.grad`` in place). Norm clipping, Adam and the target copy
    then each run as one op over ~50k numbers instead of one op per parameter tensor.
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
    """Online + target dueling networks, an Adam optimizer and a replay buffer.

    The update pass binds the networks' flat parameter storage and the buffer's batch tensors
    when the learner is made: load weights with ``load_state_dict`` (it copies in place), never
    by replacing ``q``, ``target``, ``buffer`` or their parameter tensors.
    """

    def __init__(self, obs_dim: int, n_actions: int, cfg: DQNConfig, seed: int):
        self.cfg = cfg
        self.q = DuelingQNet(obs_dim, n_actions, seed=seed)
        self.target = DuelingQNet(obs_dim, n_actions)
        self.target.load_state_dict(self.q.state_dict())
        self.target.requires_grad_(False)
        self._flat, self._flat_grad = flatten_parameters(self.q)
        self._flat_target, _ = flatten_parameters(self.target)
        # The optimizer object holds Adam's state and hyperparameters (its state_dict is the
        # saved format); ``update`` runs its fused kernel directly.
        self.optimizer = torch.optim.Adam([self._flat], lr=cfg.lr, fused=True)
        group = self.optimizer.param_groups[0]
        assert not (group["amsgrad"] or group["maximize"] or group["weight_decay"])
        self.buffer = ReplayBuffer(
            cfg.buffer_size, obs_dim, cfg.batch_size, seed=seed + 1, gamma=cfg.gamma
        )
        self.n_updates = 0
        self._pass = _UpdatePass(self)
        self._native = self._pass.native()  # None: the Python pass (the same bits, slower)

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
        if self._native is not None:
            loss = self._native_update()
        else:
            loss = self._pass.gradient()
            self._clip_and_step()
        self.n_updates += 1
        if self.n_updates % self.cfg.target_update_every == 0:
            self.sync_target()
        return loss

    def _native_update(self) -> float:
        """``gradient`` + ``_clip_and_step`` as one C++ call (``copilot/native.py``); the draw
        of the batch's indices stays here (numpy's generator is the saved sampler state)."""
        self._pass.draw()
        state = self.optimizer.state[self._flat]
        if not state:
            self._adam_state(state)
        group = self.optimizer.param_groups[0]
        beta1, beta2 = group["betas"]
        return self._native.run(
            state["exp_avg"], state["exp_avg_sq"], state["step"], group["lr"], beta1, beta2,
            group["eps"], self.cfg.max_grad_norm,
        )  # fmt: skip

    def _adam_state(self, state: dict) -> None:
        """Adam's state as ``Adam.step(fused=True)`` creates it at its first step."""
        state["step"] = torch.zeros((), dtype=torch.float32)
        state["exp_avg"] = torch.zeros_like(self._flat, memory_format=torch.preserve_format)
        state["exp_avg_sq"] = torch.zeros_like(self._flat, memory_format=torch.preserve_format)

    def _clip_and_step(self) -> None:
        grad = self._flat_grad
        # clip_grad_norm_(max_norm) over the one flat gradient, done only when it changes
        # something; the coefficient is computed in double, as this learner always has (a float32
        # coefficient would round differently in ~40 % of clipped steps: other training runs).
        norm = float(torch.linalg.vector_norm(grad))
        if norm > self.cfg.max_grad_norm:
            grad.mul_(self.cfg.max_grad_norm / (norm + 1e-6))
        # Adam.step(fused=True) without its per-call Python machinery: the same state tensors,
        # created as Adam creates them, and the same kernel call (torch.optim.adam._fused_adam).
        group = self.optimizer.param_groups[0]
        state = self.optimizer.state[self._flat]
        if not state:
            self._adam_state(state)
        step = state["step"]
        step.add_(1)
        beta1, beta2 = group["betas"]
        torch._fused_adam_(
            [self._pass.flat], [grad], [state["exp_avg"]], [state["exp_avg_sq"]], [], [step],
            lr=group["lr"], beta1=beta1, beta2=beta2, weight_decay=0.0, eps=group["eps"],
            amsgrad=False, maximize=False,
        )  # fmt: skip


class _UpdatePass:
    """Loss and gradient of one double-DQN batch, written out by hand over preallocated buffers.

    The forward passes are ``DuelingForward`` (bit for bit the module's); the backward pass is the
    one autograd derives for ``DQNLearner``'s loss, op for op with the same kernels on the same
    shapes (``mm`` for each linear layer's input and weight gradients, ``sum`` for its bias,
    tanh's and relu's backward kernels), except that it skips what autograd computes and throws
    away: the gradient through online(s'), which only picks the argmax (its rows are all zero).
    Weight gradients are written straight into the learner's flat gradient, every element of it,
    so it needs no zeroing. ``gradient()`` is one closure over all these tensors (as
    ``DuelingForward.run``): at ~60 small ops per update, attribute look-ups cost ~7 %.
    """

    def __init__(self, learner: DQNLearner):
        self.flat = learner._flat.detach()
        self._buffer = learner.buffer
        self.gradient = self._compile(learner)

    def draw(self) -> None:
        """The batch's indices: ``ReplayBuffer.sample``'s draw (the C++ pass does the rest)."""
        buf = self._buffer
        if buf.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        buf._np_idx[:] = buf.rng.integers(0, buf.size, size=buf.batch_size)

    def native(self):
        """The C++ pass over this pass's tensors, or None where it cannot be built."""
        module = native.load()
        if module is None:
            return None
        named = [self.tensors[name] for name in native.TENSORS]
        layers = [t for layer in self.forward.layers for net in layer for t in net]
        return module.Update(named, layers, [t for pair in self.copies for t in pair])

    def _compile(self, learner: DQNLearner):
        b, buf = learner.cfg.batch_size, learner.buffer
        # Views of the flat tensors, as flatten_parameters made them (detached: no autograd).
        params = [p.detach() for p in learner.q.parameters()]
        w1, _, w2, _, wa1, _, wa2, _, wv1, _, wv2, _ = params
        # Each gradient is computed into a buffer aligned as a fresh tensor is (64 bytes), as
        # autograd's are: MKL's result for some of these shapes depends on the output's (and
        # operands') 16-byte alignment (measured on an AMD EPYC), and a parameter's slot in the
        # flat gradient may not be aligned. Misaligned slots get a scratch buffer, copied in.
        copies: list[tuple[torch.Tensor, torch.Tensor]] = []  # (flat gradient slot, scratch)
        grads = []
        for p in learner.q.parameters():
            if p.grad.data_ptr() % 64:
                copies.append((p.grad, torch.zeros(p.grad.shape)))
            grads.append(copies[-1][1] if copies and copies[-1][0] is p.grad else p.grad)
        gw1, gb1, gw2, gb2, gwa1, gba1, gwa2, gba2, gwv1, gbv1, gwv2, gbv2 = grads
        target = [p.detach() for p in learner.target.parameters()]
        # online(s) and online(s') in one forward of 2B rows (obs_pair), target(s') of B rows;
        # one DuelingForward for both networks, so each elementwise op covers both.
        f = DuelingForward([params, target], [buf.obs_pair, buf.obs_pair[b:]])
        forward, sample, obs = f.run, buf.sample, buf.obs_pair[:b]
        actions = buf.b_actions
        rewards, discounts = buf.b_rewards.unsqueeze(1), buf.b_discounts.unsqueeze(1)
        q_online = f.q[f.rows_of(0)]
        q_s, q_next, q_target = q_online[:b], q_online[b:], f.q[f.rows_of(1)]
        # The B rows of s of each activation (the first rows: contiguous row blocks).
        h1, h2, ha, hv = f.h1[:b], f.h2[:b], f.ha[:b], f.hv[:b]
        z = torch.zeros
        next_actions = torch.zeros(b, 1, dtype=torch.long)
        next_q, td_target, q_sa = z(b, 1), z(b, 1), z(b, 1)
        one = torch.ones(())  # d loss / d loss
        neg_n_actions = torch.tensor(-float(learner.q.n_actions))
        # Gradients w.r.t. the activations of the B rows of s.
        d_q = z(b, 1)  # d loss / d Q(s, a) = d loss / d V(s) (Q = V + A - mean A)
        d_adv, d_q_wide = z(b, q_s.shape[1]), d_q.expand(b, q_s.shape[1])
        d_ha, d_hv = z(b, ha.shape[1]), z(b, hv.shape[1])  # contiguous, as autograd's
        d_h2, d_h2_v, d_z2 = z(b, h2.shape[1]), z(b, h2.shape[1]), z(b, h2.shape[1])
        d_h1, d_z1 = z(b, h1.shape[1]), z(b, h1.shape[1])
        # The transposed views the weight gradients dZ^T X take, made once.
        d_adv_t, d_q_t, d_ha_t, d_hv_t, d_z2_t, d_z1_t = (
            t.t() for t in (d_adv, d_q, d_ha, d_hv, d_z2, d_z1)
        )  # fmt: skip
        mm, rsum, div, argmax, gather, addcmul, add = (
            torch.mm, torch.sum, torch.div, torch.argmax, torch.gather, torch.addcmul, torch.add
        )  # fmt: skip
        huber, huber_bw, relu_bw, tanh_bw = _HUBER, _HUBER_BACKWARD, _RELU_BACKWARD, _TANH_BACKWARD

        def gradient() -> float:
            """Sample a batch, write the loss's gradient into the flat gradient; return the loss."""
            sample()  # fills obs_pair, actions, rewards, discounts (= gamma (1 - done))
            forward()
            # TD target: the online network picks a' (double DQN), the target network rates it.
            argmax(q_next, 1, keepdim=True, out=next_actions)
            gather(q_target, 1, next_actions, out=next_q)
            addcmul(rewards, discounts, next_q, out=td_target)
            gather(q_s, 1, actions, out=q_sa)
            loss = huber(q_sa, td_target, _MEAN, 1.0)  # Huber, delta 1, mean over B
            huber_bw(one, q_sa, td_target, _MEAN, 1.0, grad_input=d_q)
            # Q(s, .) = V + A - sum(A) / n: dV = dQ(s, a), dA = onehot(a) dQ(s, a) - dQ(s, a) / n.
            div(d_q_wide, neg_n_actions, out=d_adv).scatter_add_(1, actions, d_q)
            # Output layers: weight gradient = dZ^T X, bias = sum over rows, input = dZ W.
            mm(d_adv_t, ha, out=gwa2)
            rsum(d_adv, 0, out=gba2)
            mm(d_q_t, hv, out=gwv2)
            rsum(d_q, 0, out=gbv2)
            mm(d_adv, wa2, out=d_ha)
            mm(d_q, wv2, out=d_hv)
            relu_bw(d_ha, ha, 0, grad_input=d_ha)
            relu_bw(d_hv, hv, 0, grad_input=d_hv)
            # Head hidden layers; the trunk's output feeds both, so its gradient is the sum of
            # two products, added as autograd adds them (an addmm_ accumulating into the first
            # product rounds differently on some CPUs).
            mm(d_ha_t, h2, out=gwa1)
            rsum(d_ha, 0, out=gba1)
            mm(d_hv_t, h2, out=gwv1)
            rsum(d_hv, 0, out=gbv1)
            add(mm(d_ha, wa1, out=d_h2), mm(d_hv, wv1, out=d_h2_v), out=d_h2)
            # Trunk (tanh layers); the input needs no gradient.
            tanh_bw(d_h2, h2, grad_input=d_z2)
            mm(d_z2_t, h1, out=gw2)
            rsum(d_z2, 0, out=gb2)
            tanh_bw(mm(d_z2, w2, out=d_h1), h1, grad_input=d_z1)
            mm(d_z1_t, obs, out=gw1)
            rsum(d_z1, 0, out=gb1)
            for slot, scratch in copies:
                slot.copy_(scratch)
            return loss.item()

        self.forward, self.copies = f, copies
        # The same tensors by name, for the C++ pass (native.TENSORS).
        self.tensors = {
            "data": buf.data, "actions": buf.actions, "idx": buf._idx, "batch": buf._batch,
            "b_actions": actions, "obs_pair_3d": buf._obs_pair_3d, "pair_view": buf._pair_view,
            "h1": f.h1, "h2": f.h2, "ha": f.ha, "hv": f.hv, "adv": f.adv, "val": f.val, "q": f.q,
            "mean": f.mean, "n_actions": f.n_actions,
            "q_next": q_next, "q_target": q_target, "q_s": q_s, "next_actions": next_actions,
            "next_q": next_q, "rewards": rewards, "discounts": discounts, "td_target": td_target,
            "q_sa": q_sa, "one": one,
            "d_q": d_q, "d_q_wide": d_q_wide, "neg_n_actions": neg_n_actions, "d_adv": d_adv,
            "d_adv_t": d_adv_t, "d_q_t": d_q_t, "d_ha": d_ha, "d_hv": d_hv, "d_ha_t": d_ha_t,
            "d_hv_t": d_hv_t, "h2_s": h2, "h1_s": h1,
            "ha_s": ha, "hv_s": hv, "obs_s": obs,
            "w2": w2, "wa1": wa1, "wa2": wa2, "wv1": wv1, "wv2": wv2,
            "gw1": gw1, "gb1": gb1, "gw2": gw2, "gb2": gb2, "gwa1": gwa1, "gba1": gba1,
            "gwa2": gwa2, "gba2": gba2, "gwv1": gwv1, "gbv1": gbv1, "gwv2": gwv2, "gbv2": gbv2,
            "d_h2": d_h2, "d_h2_v": d_h2_v, "d_z2": d_z2, "d_z2_t": d_z2_t, "d_h1": d_h1,
            "d_z1": d_z1, "d_z1_t": d_z1_t,
            "flat": self.flat, "grad": learner._flat_grad,
        }  # fmt: skip
        return gradient
