"""The copilot's parts: network, observation, control sharing, replay, checkpoints, Copilot API."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from study_server.copilot.agent import Copilot
from study_server.copilot.checkpoint import load_qnet, manifest_path, save_qnet
from study_server.copilot.dqn import DQNConfig, DQNLearner
from study_server.copilot.network import DuelingQNet, QEvaluator
from study_server.copilot.observation import COPILOT_OBS_DIM, HISTORY, CopilotObservation
from study_server.copilot.replay import ReplayBuffer
from study_server.copilot.sharing import share_control
from study_server.lander.env import AveLunarLander
from study_server.provenance import sha256_file

torch.set_num_threads(1)  # tiny nets: threads only add overhead, and the cores are shared


def _obs(seed: int = 0) -> np.ndarray:
    obs, _ = AveLunarLander().reset(seed=seed)
    return obs


def _obs_pad_off_centre() -> np.ndarray:
    """A first observation whose pad is not at the centre (so index 8 is not already 0)."""
    return next(o for o in map(_obs, range(100)) if o[8] != 0.0)


# ---- network ----
def test_network_shape_and_dueling_identity():
    net = DuelingQNet(COPILOT_OBS_DIM, seed=0)
    x = torch.randn(7, COPILOT_OBS_DIM)
    q = net(x)
    assert q.shape == (7, 6)
    h = net.trunk(x)
    # Q = V + A - mean A, so the mean over actions of Q is V.
    torch.testing.assert_close(q.mean(dim=1, keepdim=True), net.value(h), atol=1e-5, rtol=1e-5)
    adv = net.advantage(h)
    torch.testing.assert_close(q, net.value(h) + adv - adv.mean(dim=1, keepdim=True))


def test_network_init_orthogonal_and_seeded():
    net = DuelingQNet(9, seed=3)
    w = net.trunk[2].weight.detach()  # 64 x 64, orthogonal with gain sqrt 2
    torch.testing.assert_close(w @ w.T, 2.0 * torch.eye(64), atol=1e-4, rtol=0)
    assert torch.count_nonzero(net.trunk[0].bias) == 0
    same = DuelingQNet(9, seed=3)
    other = DuelingQNet(9, seed=4)
    assert all(torch.equal(a, b) for a, b in zip(net.parameters(), same.parameters(), strict=True))
    assert not torch.equal(net.trunk[0].weight, other.trunk[0].weight)


def test_qevaluator_matches_forward_without_autograd():
    net = DuelingQNet(9, seed=0)
    ev = QEvaluator(net)
    obs = _obs()
    q = ev.q_values(obs)
    assert not q.requires_grad
    torch.testing.assert_close(q, net(torch.from_numpy(obs)[None])[0].detach())
    assert ev.greedy(obs) == int(q.argmax())


# ---- observation ----
def test_observation_masks_pad_newest_first_and_clears():
    co = CopilotObservation()
    obs = _obs_pad_off_centre()
    assert obs[8] != 0.0  # the pad is in the env observation...
    for a in (0, 3, 5):
        co.push(a)
    v = co.build(obs)
    assert v.shape == (COPILOT_OBS_DIM,) == (129,)
    assert v[8] == 0.0  # ...but masked in the copilot's
    np.testing.assert_array_equal(v[:8], obs[:8])
    hist = v[9:].reshape(HISTORY, 6)
    assert [int(r.argmax()) for r in hist[:3]] == [5, 3, 0]  # newest first
    assert hist[3:].sum() == 0 and hist.sum() == 3
    assert co.actions()[:4] == [5, 3, 0, None]
    co.reset()
    assert co.build(obs)[9:].sum() == 0
    for a in range(25):  # more than HISTORY: the oldest fall out
        co.push(a % 6)
    assert co.actions() == [(24 - i) % 6 for i in range(HISTORY)]
    with pytest.raises(ValueError):
        co.push(6)


# ---- control sharing ----
def test_sharing_rule_cases():
    q = np.array([1.0, 5.0, 3.0, 0.0, 2.0, 4.0])  # Q' = Q - 0; max Q' = 5 (action 1)
    assert share_control(q, 1, 0.0) == 1  # the best action itself is kept at alpha 0
    assert share_control(q, 2, 0.0) == 1  # alpha 0: copilot's argmax
    assert all(share_control(q, a, 1.0) == a for a in range(6))  # alpha 1: always the pilot
    # alpha 0.5: keep a pilot action with Q' >= 2.5 (actions 1, 2, 5), else argmax.
    assert [share_control(q, a, 0.5) for a in range(6)] == [1, 1, 2, 1, 1, 5]
    # the shift by min Q matters: Q' = Q - min Q, so adding a constant changes nothing
    assert [share_control(q - 100, a, 0.5) for a in range(6)] == [1, 1, 2, 1, 1, 5]
    assert share_control(np.array([-3.0, -1.0, -2.0, -4.0, -1.5, -3.5]), 4, 0.2) == 4
    assert share_control(torch.tensor(q), 2, 0.0) == 1
    with pytest.raises(ValueError):
        share_control(q, 0, 1.5)


def test_sharing_boundary_is_inclusive():
    q = np.array([0.0, 10.0, 7.0, 1.0, 1.0, 1.0])
    assert share_control(q, 2, 0.3) == 2  # Q'(2) = 7 >= 0.7 * 10
    assert share_control(q, 2, 0.29) == 1


# ---- replay ----
def test_replay_sample_pairs_rows_and_wraps():
    buf = ReplayBuffer(capacity=50, obs_dim=3, batch_size=8, seed=0, gamma=0.9)
    for i in range(70):  # wraps: the first 20 are overwritten
        buf.add(np.full(3, i), i % 6, float(i), np.full(3, i + 0.5), i % 2 == 0)
    assert len(buf) == 50
    obs_pair, actions, rewards, discounts = buf.sample()
    obs, next_obs = obs_pair[:8], obs_pair[8:]
    torch.testing.assert_close(next_obs - obs, torch.full((8, 3), 0.5))
    torch.testing.assert_close(obs[:, 0], rewards)
    assert actions.shape == (8, 1)
    assert torch.equal(actions[:, 0], rewards.long() % 6)
    # discount = gamma * (1 - done): 0 after a termination
    torch.testing.assert_close(discounts, torch.where(rewards.long() % 2 == 0, 0.0, 0.9))
    assert rewards.min() >= 20
    first = obs_pair.data_ptr()
    assert buf.sample()[0].data_ptr() == first  # preallocated: the same tensor every time
    assert torch.equal(buf.dones[:4], torch.tensor([1.0, 0.0, 1.0, 0.0]))  # rows 50, 51, ...


def test_learner_matches_a_plain_per_tensor_update():
    """Flat parameters, fused Adam, the 2B-row forward: the same numbers as the plain way."""
    import torch.nn.functional as F

    cfg = DQNConfig(target_update_every=7, max_grad_norm=0.05)  # small: clipping binds
    learner = DQNLearner(9, 6, cfg, seed=0)
    ref_q, ref_t = DuelingQNet(9, seed=0), DuelingQNet(9, seed=0)
    opt = torch.optim.Adam(ref_q.parameters(), lr=cfg.lr, foreach=False)
    rng = np.random.default_rng(0)
    for _ in range(300):
        s, s2 = rng.standard_normal(9), rng.standard_normal(9)
        a, r = int(rng.integers(6)), float(rng.standard_normal() * 5)
        learner.buffer.add(s, a, r, s2, bool(rng.random() < 0.1))
    clipped = 0
    for it in range(30):
        state = learner.buffer.rng.bit_generator.state
        obs_pair, actions, rewards, discounts = (x.clone() for x in learner.buffer.sample())
        learner.buffer.rng.bit_generator.state = state  # update() draws the same batch
        loss = learner.update()
        q = ref_q(obs_pair)
        q_sa = q[:32].gather(1, actions)[:, 0]
        with torch.no_grad():
            next_q = ref_t(obs_pair[32:]).gather(1, q[32:].argmax(1, keepdim=True))[:, 0]
            y = rewards + discounts * next_q
        ref_loss = F.smooth_l1_loss(q_sa, y)
        opt.zero_grad()
        ref_loss.backward()
        clipped += float(torch.nn.utils.clip_grad_norm_(ref_q.parameters(), 0.05)) > 0.05
        opt.step()
        if (it + 1) % 7 == 0:
            ref_t.load_state_dict(ref_q.state_dict())
        assert loss == pytest.approx(ref_loss.item(), rel=1e-5, abs=1e-6)
    assert clipped > 10
    for mine, ref in ((learner.q, ref_q), (learner.target, ref_t)):
        for p, rp in zip(mine.parameters(), ref.parameters(), strict=True):
            torch.testing.assert_close(p.detach(), rp.detach(), atol=1e-6, rtol=1e-5)


# ---- checkpoints ----
def test_checkpoint_roundtrip_identical_q_and_hash(tmp_path):
    net = DuelingQNet(COPILOT_OBS_DIM, seed=5)
    x = torch.randn(16, COPILOT_OBS_DIM)
    before = net(x).detach()
    path = tmp_path / "c.pt"
    digest = save_qnet(path, net, {"note": "test"})
    assert digest == sha256_file(path)
    manifest = json.loads(manifest_path(path).read_text())
    assert manifest["checkpoint_sha256"] == digest and manifest["note"] == "test"
    loaded, d2 = load_qnet(path)
    assert d2 == digest
    assert torch.equal(loaded(x).detach(), before)
    assert os.stat(path).st_mode & 0o644 == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.json", "c.pt"]  # no temp files


def test_checkpoint_manifest_mismatch_is_an_error(tmp_path):
    path = tmp_path / "c.pt"
    save_qnet(path, DuelingQNet(9, seed=0), {})
    m = json.loads(manifest_path(path).read_text())
    save_qnet(path, DuelingQNet(9, seed=1))  # new weights, old manifest kept
    manifest_path(path).write_text(json.dumps(m))
    with pytest.raises(ValueError, match="does not match"):
        load_qnet(path)
    load_qnet(path, verify=False)


# ---- Copilot ----
def test_copilot_load_really_loads_weights(tmp_path):
    a = Copilot(seed=1)
    for p in a.learner.q.parameters():  # weights no fresh init could produce
        p.data.add_(0.01)
    path = tmp_path / "cop.pt"
    digest = a.save(path)
    assert digest == a.sha256 == sha256_file(path)
    b = Copilot.load(path, seed=99)
    assert b.sha256 == digest
    x = torch.randn(4, COPILOT_OBS_DIM)
    assert torch.equal(a.learner.q(x), b.learner.q(x))
    assert torch.equal(b.learner.target(x), b.learner.q(x))  # target starts as the weights
    assert len(b.learner.buffer) == 0  # a fresh buffer for the participant


def test_copilot_act_pushes_pilot_action_first():
    cop = Copilot(seed=0)
    obs = _obs()
    cop.reset_episode()
    with pytest.raises(RuntimeError):
        cop.observation()
    a = cop.act(obs, 3, alpha=1.0)
    assert a == 3  # alpha 1: the pilot's action
    v = cop.observation()
    assert v[9 + 3] == 1.0 and v[9:].sum() == 1.0  # the step-t action is in the step-t obs
    cop.act(obs, 5, alpha=0.0)
    assert cop.history.actions()[:2] == [5, 3]
    cop.reset_episode()
    cop.act(obs, 0, alpha=0.5)
    assert cop.history.actions()[:2] == [0, None]  # cleared at the episode start


def test_copilot_finetune_waits_for_a_batch_then_trains_within_budget():
    cop = Copilot(seed=0)
    sha0 = cop.sha256
    rng = np.random.default_rng(0)

    def add(n):
        for _ in range(n):
            s, s2 = rng.standard_normal(129), rng.standard_normal(129)
            cop.add_transition(s, int(rng.integers(6)), float(rng.standard_normal()), s2, False)

    add(cop.finetune_learning_starts - 1)
    r = cop.finetune(10, 5.0)
    assert r["updates"] == 0 and r["loss"] is None and cop.sha256 == sha0
    add(1)
    r = cop.finetune(10, 5.0)
    assert r["updates"] == 10 and r["loss"] > 0 and cop.sha256 != sha0
    r = cop.finetune(10**6, 0.05)  # the time budget binds
    assert 0 < r["updates"] < 10**6 and r["seconds"] < 0.5


def test_copilot_saved_with_its_learner_trains_on_as_if_never_stopped(tmp_path):
    """Stop after fine-tune 1 (weights + learner state to disk), rebuild from disk with the same
    transitions, fine-tune again: bit-identical to the copilot that never stopped. Rebuilt
    without the learner state (fresh Adam, target, sampler) it is not."""
    rng = np.random.default_rng(0)
    episodes = [
        [(rng.standard_normal(129), int(rng.integers(6)), float(rng.standard_normal()),
          rng.standard_normal(129), bool(rng.random() < 0.05)) for _ in range(n)]
        for n in (80, 120)
    ]  # fmt: skip
    base = tmp_path / "pretrained.pt"
    Copilot(seed=3).save(base)
    # target_update_every 50: the target copy falls between the two fine-tunes.
    dqn = DQNConfig(target_update_every=50)

    def fed(copilot, eps):
        for ep in eps:
            for t in ep:
                copilot.add_transition(*t)
        return copilot

    live = fed(Copilot.load(base, seed=7, dqn=dqn), episodes[:1])
    assert live.finetune(70, 60.0)["updates"] == 70
    live.save(tmp_path / "ft1.pt")
    learner_sha = live.save_learner(tmp_path / "ft1.learner.pt")
    fed(live, episodes[1:])
    live.finetune(70, 60.0)

    resumed = fed(Copilot.load(tmp_path / "ft1.pt", seed=7, dqn=dqn), episodes)
    resumed.load_learner(tmp_path / "ft1.learner.pt", learner_sha)
    resumed.finetune(70, 60.0)
    assert resumed.sha256 == live.sha256
    assert torch.equal(resumed.learner._flat_target, live.learner._flat_target)

    fresh = fed(Copilot.load(tmp_path / "ft1.pt", seed=7, dqn=dqn), episodes)
    fresh.finetune(70, 60.0)
    assert fresh.sha256 != live.sha256
    with pytest.raises(ValueError, match="sha256"):
        resumed.load_learner(tmp_path / "ft1.learner.pt", "0" * 64)
