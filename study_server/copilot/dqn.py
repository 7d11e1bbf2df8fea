"""The double-DQN learner shared by the full pilot and the copilots (cleanrl ``dqn.py`` style).

Hyperparameters are those of the original (baselines ``deepq`` as configured by Reddy et al. and
AvE): Adam lr 1e-3, gamma 0.99, replay 50k, batch 32, one update per env step after 1000 steps,
hard target update every 500 updates, double DQN, Huber loss (delta 1), gradient-norm clip 10.

How one update is made fast, and why this way (``study-server bench --sections dqn`` measures
it against a plain cleanrl-style update, side by side). The arithmetic of one update (batch 32,
~48k parameters) is ~15 MFLOP of small matmuls, ~0.12 ms on one core; the rest is per-op overhead
(each torch call costs 1.5-4 us in dispatch and kernel set-up whatever its size) and memory
traffic (Adam reads and writes 4 x 190 kB). So:
- one thread: batch-32 matmuls lose more to intra-op synchronisation than they gain (on a loaded
  machine a 2-thread update can take 100x longer); callers set ``torch.set_num_threads(1)``.
- no autograd: ``_UpdatePass`` writes the backward pass out by hand, the very kernels autograd
  runs (``mm``, ``sum``, ``tanh_backward``, ``threshold_backward``, ``smooth_l1_loss_backward``)
  on the same shapes, into preallocated buffers, skipping what autograd computes and discards
  (the zero gradient through online(s'), which only picks a'). The forward passes are
  ``network.DuelingForward`` (online on 2B rows and target on B rows, each elementwise op over
  both), and weight gradients land straight in the flat gradient (no zeroing), except where a
  parameter's slot in it is not 64-byte aligned (the value head's, after the 6-float advantage
  bias): those are computed into an aligned scratch buffer and copied in, because on some CPUs
  MKL's last bit depends on its operands' 16-byte alignment (see below).
- one C++ call: ``copilot/native.py`` compiles (once per machine, g++ and ninja) the same ATen
  calls, in the same order, on the same tensors, so an update costs one Python call instead of
  ~60; where it cannot be built, one warning and the Python pass (the same bits).
- flat parameters: parameters and gradients live in one tensor each (``flatten_parameters``), so
  the norm clip, Adam and the target copy are one op each; Adam is torch's fused kernel called
  directly on the optimizer's own state (``Optimizer.step``'s Python machinery cost ~30 us).
- the replay fills preallocated batch tensors (``ReplayBuffer.sample``, the same RNG draws).
The result is bit for bit the autograd learner's: the same loss, weights, Adam moments and saved
states over 1000 updates (``tests/test_dqn_fast.py``; pretraining runs of 25 episodes without
and 10 with the bonus gave the same checkpoint sha256 before and after), so trainings and
shipped checkpoints reproduce exactly. That is a constraint, not a nicety: DQN training
amplifies a one-ulp difference to ~1e-2 relative within a few hundred updates (measured), so any
change of rounding (fused kernels, a float32 clip coefficient, per-layer Adam) fails a 1000-update
comparison with autograd and changes every trained copilot. What was tried, measured on the
2-core machine while other jobs loaded it (load average 1-13; per-update times of the 129-input
copilot net, alternating blocks):
- the autograd learner (flat parameters, fused Adam through ``optimizer.step``; this module
  before): 1.02-1.18 ms, 1.5x faster than the plain update at 1 thread.
- this hand-written pass: 0.39-0.57 ms, 2.5-2.7x the autograd learner. In ``bench --sections
  dqn`` (4 runs): 3.5-4.5x the plain update at torch's default 2 threads on a quiet machine (40-80x
  on a loaded one, where those threads spin) and 3.6-4.5x the plain update at 1 thread, for the
  129-input copilot net; 3.9-4.5x and 4.0-4.3x for the 9-input pilot net. Per part, hot: forward
  126 us (the matmuls 103 us, near MKL's peak for these shapes), backward 85 us, Adam and clip
  37 us, sampling 12 us; run in sequence the small ops cost 2-4x their hot time (cold code and
  data), which is most of what is left. Closures instead of attribute look-ups: -7 %.
- ``torch.compile`` (inductor, this torch 2.13 CPU build with gcc 12) of the same hand-derived
  update as one graph (forward, backward, clip, Adam): works, but takes 60 s to compile in every
  new process, runs 0.66 ms per update (3.4x), and its fused kernels round differently: 6e-2
  relative off the autograd weights after 1000 updates (DQN amplifies one ulp; see the tests).
- TorchScript (``torch.jit.script``) of the hand-written forward: no faster than Python (88 vs
  86 us): the per-op cost is ATen's dispatch and kernel set-up, not the interpreter's.
- ``torch.inference_mode`` around the update: no gain (397 vs 404 us, best of 6000).
- a hand-written 6-op Adam over the flat tensor: 59 us, against 34 us for the fused kernel.
- numpy: its OpenBLAS rounds differently from MKL (and took 49 us for the 64x64x256 matmul that
  takes 14 us in torch). Batching online and target through ``baddbmm``: bit for bit except the
  256 -> 1 value layer, but the target would then run 2B rows: no gain.

Issue 13 (2026-12-20; this 2-core machine is now an AMD EPYC with AVX2, shared with other
engineers' test runs: load average 1.4-22 during the figures below):
- bit identity had been lost here before any change: on this CPU, MKL's last bit for some of
  these matmul shapes depends on where its operands and output sit (16-byte alignment, row
  stride) and on whether it accumulates (``addmm_``) or adds a finished product, and the pass
  differed from autograd in all three (the head's hidden activations side by side in one
  buffer, the trunk gradient by ``addmm_``, the value head's gradient slot misaligned in the
  flat gradient), so ``tests/test_dqn_fast.py`` failed at its first update. The pass now lays
  its tensors out as autograd does (separate contiguous head buffers, ``mm`` + ``add``, aligned
  scratch buffers copied into misaligned slots: +4 small ops), and matches it bit for bit here
  again; being autograd's very calls on autograd's layout, it should on any CPU.
- one C++ call per update (``copilot/native.py``): the same ATen calls, in the same order, on
  the same tensors (bit for bit the Python pass: tested over 1000 updates, after a restored
  Adam state and on a pretraining with the bonus). Its first build takes ~80 s of one core
  (77 s at load average 1.4); later processes load it in ~1.5 s. Against the Python pass in
  alternating blocks: 1.10 vs 1.35 ms (129 inputs), 0.94 vs 1.15 ms (9 inputs) at load ~18;
  in three ``bench --sections dqn --quick`` runs (load 20, 6, 2): -8 %, -16 %, -23 % (129
  inputs) and -30 %, -27 %, -22 % (9 inputs). Kept: the default where g++ and ninja are (the
  Python pass is ~60 ops of 1.5-4 us binding and dispatch each; what is left is ATen's own
  dispatch and the kernels).
- the issue's floors, not shown met: at these loads the plain update's figures mean little
  (1 thread 3.7-57 ms, 2 threads 12 ms-2.2 s against 1.9 ms quiet, its threads spinning against
  the other jobs): ours was 5.7x, 11.7x, 52.8x the 1-thread plain update (129 inputs) in those
  runs, a figure of the load, not of a quiet machine. From the quiet figures above (0.51 ms
  Python pass, 1.89 ms plain), -20 % gives ~0.41 ms, ~4.6x: an estimate, not a measurement.
  Pretraining in the same runs (500 steps each, alternating episodes of ours and the old
  loop): 2.22x, 2.72x, 1.75x the old loop without the bonus and 1.84x, 1.99x, 1.73x with it
  (floors: 3x, 2x). A faster update alone cannot get there: quiet, the old loop's step was
  1.58 ms (no bonus) and ours 0.75 ms, of which ~0.24 ms is not the update (acting, the pilot,
  env, replay add, bookkeeping); with a 0.41 ms update, 3x (0.53 ms a step) would leave 0.12
  ms for the rest, and with the bonus (2.32 ms old, ~1.27 ms ours) 2x needs another 0.11 ms
  off a step whose extra time is the bonus's Box2D rollouts.
- where a training step's time goes besides the update (cProfile of a 3000-step pretraining
  without the bonus, Python pass): the update ~65 %, ``Episode.step`` ~28 % (``Copilot.act``
  half of it: history, observation, one-row forward, sharing; the env's physics a quarter), the
  replay add and the episode's bookkeeping the rest: no single part worth more than a few
  percent of a step, and those parts live in ``episode.py`` and the env, which other work owns.
- acting's one-row forward as one C++ call too (``native.Forward``, keeping the GIL; the same
  ATen calls as ``DuelingForward``'s closure, bit for bit): Q-values of one observation 0.075 ms
  against 0.105 ms the closure (0.228 ms the module forward), ``Copilot.act`` 0.119 ms. The
  first ``bench --sections dqn`` with it, on the machine with nothing else running (load 1.6-2.5,
  left from the run before): the update 0.89 ms, 5.3x the plain update (5.2x at 1 thread; 9
  inputs: 6.0x, 5.0x), the fine-tune of a 500-step episode 0.39 s, pretraining 839 steps/s
  without the bonus (2.66x the old loop's 315) and 408 with it (1.83x the old loop's 223). The
  update's floor is met; the throughput floors (3x, 2x) are not: a step without the bonus is
  now 1.19 ms, of which the update is about three quarters (py-spy) and the one-row forward of
  the copilot and the pilot most of the rest.
- lockstep seeds (K learners' networks stacked and updated with ``bmm``): a prototype (autograd
  over ``baddbmm`` forwards, one fused Adam over the K flat parameter vectors, one thread, the
  sweep's two trainings running at nice 10 beside it) took 2.68, 2.39, 1.42, 1.51 and 1.58 ms
  per seed per update at K = 1, 2, 4, 6, 8, against 0.62 ms for this pass alone in the same
  conditions. Past K = 4 the time grows with K: at K = 8, 120 MFLOP in 12.6 ms is ~10 GFLOP/s,
  where this pass's per-seed ``mm`` calls reach ~40 (their share of its time, below), so on this
  CPU torch's batched matmuls lose more than the per-op overhead they share out (and stacking
  would change rounding against a solo run). Not built.
- the C++ pass calling the CPU kernels directly (``at::cpu::``, skipping the dispatcher; the same
  kernels, bit for bit over 1000 updates): 0.634 against 0.619 ms, no gain. In a pretraining
  step the update's time is now mostly MKL's sgemm (about 40 % of the update, py-spy with native
  frames) and tanh (7 %), near their peak for these shapes, and the bonus's time Box2D's solver
  (its 180 velocity iterations per rollout step). Both are the same math by requirement (any
  change of rounding changes every trained copilot), so the throughput floors are not reachable
  by removing overhead on this 2-core machine: the closing note of issue 13 says so.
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
