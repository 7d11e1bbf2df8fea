"""Bench section ``dqn``: copilot acting, one DQN update (ours vs the reference), fine-tune,
pretraining.

- ``copilot act``: ``Copilot.act`` end to end (history push, 129-dim obs, Q-values, sharing), the
  call a 50 Hz game loop makes every step, and its Q-values alone; ours (``QEvaluator``: a
  ``DuelingForward`` of one row) against the module forward under ``inference_mode`` (what
  ``QEvaluator`` did before, same Q-values bit for bit), alternating call blocks.
- ``DQN update``: one double-DQN gradient step on batch 32, ours (``DQNLearner.update``, the
  hand-written backward pass) and the reference update (``copilot/reference_dqn.py``: the same
  math by module forwards and autograd, cleanrl style, which ours equals bit for bit) on batches
  from the same kind of buffer, at torch's default threads and at 1, measured in alternating
  blocks so that load from other processes hits both alike; the note gives the speed-up (the
  issue asks for >= 4x) and which pass ran (C++ or, where it could not be built, Python); a
  second row times the Python pass, the fallback.
- ``fine-tune, 500-step episode``: the server section's figure (``bench.server.finetune_seconds``:
  500 updates on a 500-transition buffer plus the checkpoint and learner-state saves), here
  beside the update it is made of.
- ``pretrain``: env steps per second of the real training loop (``run_copilot_episode`` with
  learning on), with and without the empowerment bonus, against the old loop (module forwards
  for acting, the reference update: ``_Loop(old=True)``) in alternating episodes; the issue asks
  for >= 3x without the bonus and >= 2x with it.
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from study_server.bench import Row, summarize, time_calls
from study_server.copilot.agent import Copilot
from study_server.copilot.dqn import DQNConfig, DQNLearner
from study_server.copilot.network import DuelingQNet
from study_server.copilot.observation import COPILOT_OBS_DIM
from study_server.copilot.reference_dqn import ReferenceDQN
from study_server.lander.env import N_ACTIONS, OBS_DIM, AveLunarLander
from study_server.paths import FULL_PILOT

# torch's default intra-op thread count, read before anything in this process changes it.
DEFAULT_THREADS = torch.get_num_threads()


class ModuleQEvaluator:
    """What ``QEvaluator`` was before ``DuelingForward``: the module forward of one preallocated
    row under ``inference_mode`` (the same Q-values, bit for bit)."""

    def __init__(self, net: DuelingQNet):
        self.net = net
        self._row = torch.zeros(1, net.obs_dim)
        self._np_row = self._row.numpy()[0]

    def q_values(self, obs) -> torch.Tensor:
        self._np_row[:] = obs
        with torch.inference_mode():
            return self.net(self._row)[0]

    def q_array(self, obs) -> np.ndarray:  # as Copilot.act read them before
        return self.q_values(obs).numpy()


def _ours(obs_dim: int, seed: int, cfg: DQNConfig) -> DQNLearner:
    learner = DQNLearner(obs_dim, N_ACTIONS, cfg, seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(5000):
        obs, next_obs = rng.standard_normal(obs_dim), rng.standard_normal(obs_dim)
        action, reward = int(rng.integers(N_ACTIONS)), float(rng.standard_normal())
        learner.buffer.add(obs, action, reward, next_obs, bool(rng.random() < 0.01))
    return learner


class _Reference:
    """The reference update (``copilot/reference_dqn.py``) on batches drawn as ours draws them,
    from a buffer filled as ours is."""

    def __init__(self, obs_dim: int, seed: int, cfg: DQNConfig):
        self.source = _ours(obs_dim, seed, cfg)
        self.ref = ReferenceDQN.copy_of(self.source)

    def update(self) -> float:
        return self.ref.update(self.source.buffer.sample())


def _updates(seed: int, rounds: int, per_round: int) -> list[Row]:
    cfg = DQNConfig()
    rows = []
    for obs_dim, label in ((COPILOT_OBS_DIM, "copilot 129-dim"), (OBS_DIM, "full pilot 9-dim")):
        ref, ours = _Reference(obs_dim, seed, cfg), _ours(obs_dim, seed, cfg)
        python = _ours(obs_dim, seed, cfg)
        python._native = None  # the fallback where no C++ compiler is at hand
        ref_s, ref1_s, ours_s, python_s = [], [], [], []
        # Many short rounds, each timing all three, so that load from other processes (the
        # cores are shared) falls on all three alike.
        for _ in range(rounds):
            torch.set_num_threads(DEFAULT_THREADS)
            ref_s.append(time_calls(ref.update, per_round, warmup=3))
            # Ours runs single-threaded, as train/eval set it: batch-32 matmuls lose more to
            # thread synchronisation than they gain. Let the multi-threaded pool's spinning
            # workers go idle before timing single-threaded code.
            torch.set_num_threads(1)
            time.sleep(0.05)
            for _ in range(2):  # interleave the two single-threaded ones call by call
                ref1_s.append(time_calls(ref.update, per_round // 2, warmup=1))
                ours_s.append(time_calls(ours.update, per_round // 2, warmup=1))
                python_s.append(time_calls(python.update, per_round // 2, warmup=1))
        p, p1, o = np.concatenate(ref_s), np.concatenate(ref1_s), np.concatenate(ours_s)
        py = np.concatenate(python_s)
        rows.append(
            summarize(
                "dqn", f"DQN update, reference ({label})", p,
                "copilot/reference_dqn.py: batch 32, 3 module forwards, autograd, fused Adam; "
                f"{DEFAULT_THREADS} threads",
            )
        )  # fmt: skip
        rows.append(summarize("dqn", f"DQN update, reference, 1 thread ({label})", p1, "same code"))
        pass_name = "C++ pass" if ours._native is not None else "Python pass: no C++ build"
        rows.append(
            summarize(
                "dqn", f"DQN update, ours ({label})", o,
                f"{pass_name}; {np.median(p) / np.median(o):.2f}x faster than the reference "
                f"({np.median(p1) / np.median(o):.2f}x at 1 thread), median; "
                f"load average {os.getloadavg()[0]:.1f}",
            )
        )  # fmt: skip
        rows.append(
            summarize(
                "dqn", f"DQN update, ours, Python pass ({label})", py,
                f"the fallback; {np.median(p) / np.median(py):.2f}x faster than the reference "
                f"({np.median(p1) / np.median(py):.2f}x at 1 thread)",
            )
        )  # fmt: skip
    return rows


def _act(seed: int, n: int, rounds: int) -> list[Row]:
    torch.set_num_threads(1)
    ours, before = Copilot(seed=seed), Copilot(seed=seed)
    before.policy = ModuleQEvaluator(before.learner.q)
    env = AveLunarLander()
    obs, _ = env.reset(seed=seed)
    obs129 = ours.observation_for(obs)
    pilot_actions = np.random.default_rng(seed).integers(0, N_ACTIONS, n)
    samples: dict[str, list[np.ndarray]] = {k: [] for k in ("act", "act0", "q", "q0")}
    per = max(n // rounds, 1)
    for _ in range(rounds):  # alternating blocks: load from other processes hits both alike
        for key, copilot in (("act", ours), ("act0", before)):
            it = iter(pilot_actions)
            samples[key].append(
                time_calls(lambda c=copilot, it=it: c.act(obs, int(next(it)), 0.7), per, 3)
            )
        for key, policy in (("q", ours.policy), ("q0", before.policy)):
            samples[key].append(time_calls(lambda p=policy: p.q_values(obs129), per))
    s = {k: np.concatenate(v) for k, v in samples.items()}

    def ratio(a: str, b: str) -> str:
        return f"{np.median(s[b]) / np.median(s[a]):.2f}x faster than before, median"

    act = "copilot act (history + obs + Q + sharing)"
    return [
        summarize("dqn", act, s["act"], ratio("act", "act0")),
        summarize("dqn", "copilot act, before (module forward, inference_mode)", s["act0"],
                  "same Q-values bit for bit"),
        summarize("dqn", "copilot Q-values of one obs (QEvaluator)", s["q"], ratio("q", "q0")),
        summarize("dqn", "copilot Q-values of one obs, before", s["q0"], "module forward"),
    ]  # fmt: skip


def _finetune(seed: int, repeats: int) -> Row:
    from study_server.bench.server import finetune_seconds

    torch.set_num_threads(1)
    ft = finetune_seconds(repeats, seed)
    return Row("dqn", "fine-tune, 500-step episode", "s", float(np.median(ft)), float(ft.max()),
               f"500 updates + checkpoint and learner-state save, median of {repeats}")  # fmt: skip


class _Loop:
    """One pretraining loop (``run_copilot_episode`` with learning), ours or the old one: the
    old one acts through module forwards (``ModuleQEvaluator``, copilot and full pilot) and
    learns by the reference update; everything else is the same code."""

    def __init__(self, seed: int, c_emp: float, old: bool):
        from study_server.copilot.checkpoint import load_qnet
        from study_server.copilot.full_pilot import make_pilot
        from study_server.copilot.train import control_spec
        from study_server.lander.empowerment import EmpowermentConfig

        self.name = "laggy" if FULL_PILOT.exists() else "sensor"
        self.pilot = make_pilot(self.name, FULL_PILOT if self.name == "laggy" else None, seed)
        self.copilot = Copilot(seed=seed)
        if old:
            if self.name == "laggy":
                old_full = ModuleQEvaluator(load_qnet(FULL_PILOT)[0])
                self.pilot.full.greedy = lambda obs: int(old_full.q_values(obs).argmax())
            learner = self.copilot.learner
            ref = ReferenceDQN(learner.q, learner.target, learner.cfg)  # takes over its nets
            learner.update = lambda: ref.update(learner.buffer.sample())
            self.copilot.policy = ModuleQEvaluator(learner.q)
        self.spec = control_spec(0.7, c_emp, EmpowermentConfig(n_rollouts=10, horizon=5))
        self.bonus = self.spec.bonus(seed)
        self.env = AveLunarLander(max_steps=1000)
        self.seed, self.episode, self.steps, self.seconds = seed, 0, 0, 0.0

    def run(self, learning_starts: int, timed: bool) -> None:
        from study_server.copilot.train import run_copilot_episode

        s = self.seed + self.episode
        t0 = time.perf_counter()
        rec = run_copilot_episode(
            self.env, self.pilot, self.copilot, self.spec, s, s, self.bonus, learn=True,
            learning_starts=learning_starts,
        )  # fmt: skip
        if timed:
            self.seconds += time.perf_counter() - t0
            self.steps += rec["steps"]
        self.episode += 1


def _throughput(seed: int, steps: int, c_emp: float) -> list[Row]:
    torch.set_num_threads(1)
    ours, old = _Loop(seed, c_emp, old=False), _Loop(seed, c_emp, old=True)
    learning_starts = min(1000, steps // 4)
    # Warm both buffers (not timed), then alternate episodes of the two loops (one update per
    # step), so that load from other processes falls on both alike.
    warm = 0
    while warm < learning_starts:
        for loop in (ours, old):
            loop.run(learning_starts=10**9, timed=False)
        warm = len(ours.copilot.learner.buffer)
    while ours.steps < steps:
        for loop in (old, ours):
            loop.run(learning_starts=0, timed=True)
    rate, old_rate = ours.steps / ours.seconds, old.steps / old.seconds
    label = "with emp (pooled, 10x5)" if c_emp > 0 else "without emp"
    load = os.getloadavg()[0]
    return [
        Row("dqn", f"pretrain throughput {label}", "steps/s", rate, None,
            f"{ours.name} pilot; {rate / old_rate:.2f}x the old loop, alternating episodes; "
            f"load average {load:.1f}"),
        Row("dqn", f"pretrain throughput {label}, old loop", "steps/s", old_rate, None,
            "module forwards for acting, the reference update (autograd)"),
    ]  # fmt: skip


def measure(cfg) -> list[Row]:
    quick = cfg.quick
    # Few calls per block: on a loaded machine a multi-threaded reference update can take 100x its
    # idle time (threads spin against other processes), and the bench must still finish.
    rows = _act(cfg.seed, 200 if quick else 3000, rounds=2 if quick else 10)
    rows += _updates(cfg.seed, rounds=3 if quick else 25, per_round=20 if quick else 40)
    rows.append(_finetune(cfg.seed, 1 if quick else 3))
    steps = 500 if quick else 3000
    rows += _throughput(cfg.seed, steps, 0.0)
    try:
        rows += _throughput(cfg.seed, steps, 0.001)
    except ImportError as e:
        rows.append(Row("dqn", "pretrain throughput with emp", "steps/s", float("nan"), None,
                        f"not measured: {e}"))  # fmt: skip
    return rows
