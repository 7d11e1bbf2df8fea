"""The hand-written DQN update and forward pass compute what plain torch computes.

``DQNLearner.update`` runs its own backward pass (``dqn._UpdatePass``, one C++ call by
``native.py``) and ``QEvaluator`` its own forward (``network.DuelingForward``); these tests hold
both to plain torch. The trajectory tests hold the learner to the reference update
(``copilot/reference_dqn.py``: module forwards, ``loss.backward()``, the norm clip, Adam) bit for
bit over 1000 updates, which only a reference rounding exactly as the learner does can pass (DQN
grows a one-ulp difference to ~1e-2 relative within a few hundred updates: the reference's
docstring says which two details of its float recipe are the learner's). The per-step test then
checks each update against the stock pieces themselves (per-layer parameters, ``clip_grad_norm_``,
``torch.optim.Adam`` with its defaults) from the learner's own state, where no chaos builds up.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from study_server.copilot import native
from study_server.copilot.agent import Copilot
from study_server.copilot.checkpoint import load_qnet
from study_server.copilot.dqn import DQNConfig, DQNLearner, flatten_parameters
from study_server.copilot.network import DuelingForward, DuelingQNet, QEvaluator
from study_server.copilot.observation import COPILOT_OBS_DIM, CopilotObservation
from study_server.copilot.reference_dqn import ReferenceDQN, q_values, td_loss
from study_server.lander.env import OBS_DIM, AveLunarLander

torch.set_num_threads(1)

CHECKPOINTS = sorted((Path(__file__).resolve().parents[1] / "checkpoints").glob("*.pt"))


def filled_learner(obs_dim: int, cfg: DQNConfig, seed: int = 0, n: int = 3000) -> DQNLearner:
    learner = DQNLearner(obs_dim, 6, cfg, seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(n):
        s, s2 = rng.standard_normal(obs_dim), rng.standard_normal(obs_dim)
        a, r = int(rng.integers(6)), float(rng.standard_normal() * 3)
        learner.buffer.add(s, a, r, s2, bool(rng.random() < 0.05))
    return learner


def next_batch(learner: DQNLearner) -> tuple[torch.Tensor, ...]:
    """The batch the learner's next ``update()`` will draw (the sampler's state is put back)."""
    state = learner.buffer.rng.bit_generator.state
    batch = tuple(x.clone() for x in learner.buffer.sample())
    learner.buffer.rng.bit_generator.state = state
    return batch


@pytest.mark.parametrize("obs_dim", [COPILOT_OBS_DIM, OBS_DIM])
def test_1000_updates_bit_for_bit_those_of_plain_autograd(obs_dim):
    # A small clip threshold so that clipping binds in some updates and not in others, and a
    # target copy every 100 updates (10 copies).
    cfg = DQNConfig(target_update_every=100, max_grad_norm=2.0)
    learner = filled_learner(obs_dim, cfg)
    ref = ReferenceDQN.copy_of(learner)
    for _ in range(1000):
        ref_loss = ref.update(next_batch(learner))
        assert learner.update() == ref_loss
    assert 100 < ref.clipped < 900
    assert learner.n_updates == ref.n_updates == 1000
    ours = learner._flat.detach()
    assert float((ours - ref.flat.detach()).norm() / ours.norm()) < 1e-5  # the bar
    assert torch.equal(ours, ref.flat.detach())  # and in fact every bit
    for mine, theirs in ((learner.q, ref.q), (learner.target, ref.target)):
        for p, rp in zip(mine.parameters(), theirs.parameters(), strict=True):
            assert torch.equal(p, rp)
    mine, theirs = learner.optimizer.state[learner._flat], ref.optimizer.state[ref.flat]
    assert list(mine) == list(theirs) == ["step", "exp_avg", "exp_avg_sq"]
    assert all(torch.equal(mine[k], theirs[k]) for k in mine)


def test_each_update_is_the_stock_torch_step_from_the_same_state():
    """Per layer parameters, clip_grad_norm_, torch.optim.Adam with its defaults (not fused):
    each of 300 updates agrees with the stock step taken from the learner's state before it."""
    cfg = DQNConfig(target_update_every=50, max_grad_norm=2.0)
    learner = filled_learner(COPILOT_OBS_DIM, cfg, seed=1)
    sizes = [p.numel() for p in learner.q.parameters()]
    clipped = 0
    for _ in range(300):
        q, target = DuelingQNet(COPILOT_OBS_DIM), DuelingQNet(COPILOT_OBS_DIM)
        q.load_state_dict(learner.q.state_dict())
        target.load_state_dict(learner.target.state_dict())
        opt = torch.optim.Adam(q.parameters(), lr=cfg.lr)
        if learner.n_updates:
            state = learner.optimizer.state[learner._flat]
            m, v, step = state["exp_avg"], state["exp_avg_sq"], state["step"]
            per_layer = zip(m.split(sizes), v.split(sizes), q.parameters(), strict=True)
            for mi, vi, p in per_layer:
                opt.state[p] = {
                    "step": step.clone(),
                    "exp_avg": mi.view_as(p).clone(),
                    "exp_avg_sq": vi.view_as(p).clone(),
                }
        loss = td_loss(q, target, next_batch(learner), cfg.batch_size)
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(q.parameters(), cfg.max_grad_norm)
        clipped += float(norm) > cfg.max_grad_norm
        opt.step()
        assert learner.update() == pytest.approx(loss.item(), rel=1e-6)
        for p, rp in zip(learner.q.parameters(), q.parameters(), strict=True):
            torch.testing.assert_close(p.detach(), rp.detach(), rtol=1e-5, atol=1e-8)
    assert 30 < clipped < 270


def test_learner_states_in_the_stock_adam_format_restore_and_train_on_identically():
    """A learner state written by the autograd learner (torch Adam's own step and state_dict,
    as sessions saved them before) restores into the fast learner, which then trains on bit for
    bit as the autograd one; and the fast learner's states carry the same bytes."""
    cfg = DQNConfig(target_update_every=30)
    learner = filled_learner(COPILOT_OBS_DIM, cfg)
    ref = ReferenceDQN.copy_of(learner)
    for _ in range(40):
        batch = next_batch(learner)
        learner.buffer.sample()  # the sampler moves on as the learner's would
        ref.update(batch)
    old_state = {
        "target": torch.cat([p.detach().reshape(-1) for p in ref.target.parameters()]),
        "optimizer": ref.optimizer.state_dict(),
        "n_updates": ref.n_updates,
        "sampler": json.dumps(learner.buffer.rng.bit_generator.state),
    }
    buf = io.BytesIO()
    torch.save(old_state, buf)
    buf.seek(0)
    resumed = filled_learner(COPILOT_OBS_DIM, cfg)
    resumed.q.load_state_dict(ref.q.state_dict())
    resumed.load_training_state(torch.load(buf, weights_only=True))
    for _ in range(40):
        batch = next_batch(resumed)
        assert resumed.update() == ref.update(batch)
    assert torch.equal(resumed._flat.detach(), ref.flat.detach())
    mine, theirs = io.BytesIO(), io.BytesIO()
    torch.save(resumed.training_state()["optimizer"], mine)
    torch.save(ref.optimizer.state_dict(), theirs)
    assert mine.getvalue() == theirs.getvalue()


def fixed_observations(obs_dim: int, n: int = 64) -> np.ndarray:
    """Real env observations of random play; for the copilot, with random pilot histories."""
    env, rng = AveLunarLander(), np.random.default_rng(0)
    history, rows = CopilotObservation(), []
    obs, _ = env.reset(seed=0)
    while len(rows) < n:
        action = int(rng.integers(6))
        history.push(action)
        rows.append(history.build(obs) if obs_dim == COPILOT_OBS_DIM else obs.copy())
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset(seed=len(rows))
            history.reset()
    return np.stack(rows).astype(np.float32)


@pytest.mark.parametrize("path", CHECKPOINTS, ids=lambda p: p.name)
def test_shipped_checkpoints_q_values_unchanged(path):
    """Each shipped network, loaded the way the study loads it, holds the saved weights exactly
    and gives on fixed observations the Q-values of the plain module forward, bit for bit: one
    observation at a time (acting) and in the learner's batches (online 2B rows and target B
    rows at once). (A 1-row and a 64-row matmul may round differently, so each is held to its
    own kind; and on some CPUs, an AMD EPYC measured, MKL's last bit depends on the weights'
    16-byte alignment, so acting is held to the module forward of the very parameter tensors
    it reads: the copilot's are views into the learner's flat tensor.)"""
    payload = torch.load(path, weights_only=True)
    plain = DuelingQNet(payload["obs_dim"], payload["n_actions"])
    plain.load_state_dict(payload["state_dict"])
    obs = torch.from_numpy(fixed_observations(plain.obs_dim))
    with torch.no_grad():
        batch, half = q_values(plain, obs), q_values(plain, obs[32:])  # as the learner does
    net, _ = load_qnet(path)
    if plain.obs_dim == COPILOT_OBS_DIM:
        copilot = Copilot.load(path, seed=0)
        policy, acting = copilot.policy, copilot.learner.q  # the copilot's own evaluator
    else:
        policy, acting = QEvaluator(net), net  # the full pilot's (lander.pilots.FullPilot)
    saved = payload["state_dict"]
    assert all(torch.equal(v, saved[k]) for k, v in acting.state_dict().items())
    with torch.no_grad():
        one_by_one = torch.cat([q_values(acting, o[None]) for o in obs])  # as acting calls it
    assert torch.equal(torch.stack([policy.q_values(o) for o in obs.numpy()]), one_by_one)
    params = [p.detach() for p in net.parameters()]
    q = DuelingForward([params, params], [obs, obs[32:]]).run()
    assert torch.equal(q[:64], batch) and torch.equal(q[64:], half)


def test_qevaluator_follows_replaced_parameters_and_returns_fresh_tensors():
    net = DuelingQNet(9, seed=0)
    ev = QEvaluator(net)
    x = fixed_observations(9, n=2)
    first = ev.q_values(x[0])
    kept = first.clone()
    ev.q_values(x[1])
    assert torch.equal(first, kept)  # a later call does not overwrite what a caller kept
    flat, _ = flatten_parameters(net)  # moves the parameters into new storage
    with torch.no_grad():
        flat.mul_(0.5)
    with torch.no_grad():
        assert torch.equal(ev.q_values(x[0]), q_values(net, torch.from_numpy(x[:1]))[0])
    other = DuelingQNet(9, seed=1)
    net.load_state_dict(other.state_dict(), assign=True)  # new parameter tensors
    with torch.no_grad():
        assert torch.equal(ev.q_values(x[0]), q_values(other, torch.from_numpy(x[:1]))[0])
    assert ev.greedy(x[0]) == int(ev.q_values(x[0]).argmax())


@pytest.mark.parametrize("nets", [1, 2])
def test_the_cpp_forward_is_the_python_forward_bit_for_bit(nets):
    """Acting's forward is one C++ call (copilot/native.py ``Forward``: it keeps the GIL) where
    it can be built: the same Q-values and activations as the Python closure, for one network's
    single row (acting) and for the learner's online + target batches."""
    assert native.load() is not None
    net = DuelingQNet(COPILOT_OBS_DIM, seed=3)
    params = [p.detach() for p in net.parameters()]
    obs = torch.from_numpy(fixed_observations(COPILOT_OBS_DIM, n=64))
    rows = [obs[:1]] if nets == 1 else [obs, obs[32:]]
    fast, ref = DuelingForward([params] * nets, rows), DuelingForward([params] * nets, rows)
    assert fast.run is not fast.run_python
    for _ in range(3):  # the buffers are reused: each call reads the inputs as they are now
        q_fast, q_ref = fast.run(), ref.run_python()
        assert torch.equal(q_fast, q_ref)
        for name in ("h1", "h2", "ha", "hv", "adv", "val", "mean"):
            assert torch.equal(getattr(fast, name), getattr(ref, name)), name
        obs.mul_(0.5)


@pytest.mark.slow
def test_a_build_lock_left_by_a_killed_process_does_not_hang_the_next_load():
    """torch's build lock is a file only its owner deletes: a server SIGKILLed while loading
    the module (every load holds it for about a second) left one, and every later process
    waited on it for ever, its sessions stuck loading their copilots. Now the next load goes."""
    assert native.load() is not None  # built (conftest), so the child only loads
    stale = Path(native.build_directory()) / "lock"
    stale.touch()
    code = "from study_server.copilot import native; assert native.load() is not None"
    try:
        subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    finally:
        stale.unlink(missing_ok=True)


def python_pass(learner: DQNLearner) -> DQNLearner:
    """The same learner on the Python pass (what runs where the C++ pass cannot be built)."""
    learner._native = None
    return learner


@pytest.mark.parametrize("obs_dim", [COPILOT_OBS_DIM, OBS_DIM])
def test_the_cpp_pass_is_built_and_is_the_python_pass_bit_for_bit(obs_dim):
    """The default update (the C++ pass, built with this machine's compiler) and the Python pass
    give the same loss at each of 1000 updates and the same weights, target and Adam state."""
    assert shutil.which("c++") or shutil.which("g++"), "no C++ compiler on this machine"
    cfg = DQNConfig(target_update_every=100, max_grad_norm=2.0)
    fast, ref = filled_learner(obs_dim, cfg), python_pass(filled_learner(obs_dim, cfg))
    assert fast._native is not None  # built here: the tests above ran the C++ pass
    for _ in range(1000):
        assert fast.update() == ref.update()
    assert torch.equal(fast._flat, ref._flat) and torch.equal(fast._flat_target, ref._flat_target)
    mine, theirs = fast.optimizer.state[fast._flat], ref.optimizer.state[ref._flat]
    assert all(torch.equal(mine[k], theirs[k]) for k in ("step", "exp_avg", "exp_avg_sq"))
    assert fast.buffer.rng.bit_generator.state == ref.buffer.rng.bit_generator.state


def test_the_cpp_pass_follows_a_restored_adam_state():
    """``load_training_state`` replaces Adam's state tensors; the C++ pass is handed them at each
    call, so a resumed learner goes on as the Python pass does."""
    cfg = DQNConfig(target_update_every=30)
    first = filled_learner(COPILOT_OBS_DIM, cfg)
    for _ in range(50):
        first.update()
    buf = io.BytesIO()
    torch.save(first.training_state(), buf)
    resumed = []
    for make in (lambda x: x, python_pass):
        learner = make(filled_learner(COPILOT_OBS_DIM, cfg))
        learner.q.load_state_dict(first.q.state_dict())
        buf.seek(0)
        learner.load_training_state(torch.load(buf, weights_only=True))
        resumed.append(learner)
    fast, ref = resumed
    assert fast._native is not None
    for _ in range(100):
        assert fast.update() == ref.update() == first.update()
    assert torch.equal(fast._flat, ref._flat) and torch.equal(fast._flat, first._flat)


@pytest.mark.slow
def test_pretraining_with_the_cpp_pass_writes_the_python_pass_checkpoint(tmp_path, monkeypatch):
    """A short pretraining with the bonus (the real loop: env, pilot, copilot, replay, updates)
    gives the same checkpoint bytes and episodes on either pass."""
    from study_server.copilot import native
    from study_server.copilot.train import PretrainConfig

    def pretrain(name: str) -> dict:
        cfg = PretrainConfig(
            pilot="sensor", c_emp=0.001, episodes=10, learning_starts=100, max_steps=300,
            n_rollouts=4, horizon=3, out=str(tmp_path / f"{name}.pt"), quiet=True,
        )  # fmt: skip
        copilot, manifest = cfg.train(write=False)
        assert copilot.learner.n_updates > 500
        return {"sha256": copilot.sha256, "episodes": manifest["episodes"]}

    assert native.load() is not None
    fast = pretrain("fast")
    monkeypatch.setattr(native, "_loaded", None)  # as where no compiler is at hand
    assert DQNLearner(9, 6, DQNConfig(), seed=0)._native is None
    assert pretrain("python") == fast


@pytest.mark.slow
def test_without_a_compiler_the_learner_warns_once_and_uses_the_python_pass(tmp_path):
    """No C++ compiler (CXX names a missing one, an empty build folder): one warning line, and
    the learners train, with the Python pass's results."""
    script = """
import warnings, torch
from study_server.copilot.dqn import DQNConfig, DQNLearner
torch.set_num_threads(1)
learners = [DQNLearner(9, 6, DQNConfig(), seed=0) for _ in range(2)]
for learner in learners:
    assert learner._native is None
    for i in range(40):
        learner.buffer.add([i] * 9, i % 6, 1.0, [i + 1] * 9, False)
    print(learner.update())
"""
    env = {
        **os.environ, "CXX": str(tmp_path / "no-such-compiler"),
        "TORCH_EXTENSIONS_DIR": str(tmp_path / "build"), "PYTHONWARNINGS": "default",
    }  # fmt: skip
    run = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600
    )
    assert run.returncode == 0, run.stderr
    warned = [line for line in run.stderr.splitlines() if "C++ pass could not be built" in line]
    assert len(warned) == 1, run.stderr
    assert "using the Python pass" in warned[0]
    losses = run.stdout.split()
    assert len(losses) == 2 and losses[0] == losses[1]
