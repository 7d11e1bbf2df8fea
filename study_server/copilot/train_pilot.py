"""``train-pilot``: the full pilot, the DQN on the solo env (pad visible), kept by greedy
evaluation or by baselines' own checkpoint rule (``--selection mean_reward``).
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
from tqdm import tqdm

from study_server.copilot.checkpoint import command_line, manifest_path, save_qnet
from study_server.copilot.dqn import DQNConfig, DQNLearner
from study_server.copilot.network import DuelingQNet, QEvaluator
from study_server.copilot.train import set_threads
from study_server.lander.env import N_ACTIONS, OBS_DIM, AveLunarLander
from study_server.paths import FULL_PILOT
from study_server.provenance import startup_git_version

# Seeds of the episodes that select the full pilot's checkpoint, and disjoint ones for the
# figure we report (selecting and reporting on the same episodes would overstate its skill).
PILOT_SELECT_SEED = 1_000_000
PILOT_TEST_SEED = 2_000_000


def linear_schedule(start: float, end: float, duration: int, t: int) -> float:
    slope = (end - start) / max(duration, 1)
    return max(slope * t + start, end)


def evaluate_solo_pilot(
    net: DuelingQNet, episodes: int, seed0: int, max_steps: int = 1000
) -> dict[str, int]:
    """Greedy episodes of ``net`` on the solo env with seeds ``seed0 .. seed0 + episodes - 1``."""
    env = AveLunarLander(solo=True, max_steps=max_steps)
    policy = QEvaluator(net)
    counts: dict[str, int] = {}
    for i in range(episodes):
        obs, _ = env.reset(seed=seed0 + i)
        while True:
            obs, _, terminated, truncated, info = env.step(policy.greedy(obs))
            if terminated or truncated:
                counts[info["outcome"]] = counts.get(info["outcome"], 0) + 1
                break
    return counts


@dataclass
class TrainPilotConfig:
    """Train the full pilot: the DQN on the solo env (pad visible), kept by greedy evaluation."""

    steps: int = 400_000
    """Env steps of training (the original: 500k)."""
    seed: int = 0
    """Seed of the env, the network init, exploration and replay sampling."""
    out: str = str(FULL_PILOT)
    """Where to write the best checkpoint (a JSON manifest goes beside it)."""
    lr: float = 3e-4
    """Adam learning rate (1e-3 is the original's; 3e-4 reached higher success here)."""
    eval_every: int = 20_000
    """Greedy evaluation every this many steps; the best one so far is written to --out."""
    eval_episodes: int = 100
    """Episodes per selection evaluation (fixed seeds, the same at every evaluation)."""
    test_episodes: int = 100
    """Episodes of the final report of the kept checkpoint, on seeds disjoint from selection."""
    exploration_fraction: float = 0.1
    """Epsilon goes 1 -> final_epsilon over this fraction of the steps."""
    final_epsilon: float = 0.02
    """Epsilon after the exploration phase."""
    learning_starts: int = 1000
    """Env steps before the first update."""
    max_steps: int = 1000
    """Episode step limit."""
    selection: Literal["evaluation", "mean_reward"] = "evaluation"
    """Which weights are kept. evaluation: the best of the greedy evaluations (ours). mean_reward:
    the original's (baselines deepq.learn, which the original's full pilot ran, ave:
    policies/full_pilot.py:15-23): every --checkpoint-every steps past --learning-starts once
    more than 100 episodes began, the weights whose mean return over the last 100 ended episodes,
    rounded to 0.1, beat every earlier such check; the last weights if no check ever passed.
    The greedy evaluations still run, and are recorded, either way."""
    checkpoint_every: int = 10_000
    """--selection mean_reward: steps between its checks (baselines' checkpoint_freq)."""

    def run(self) -> None:
        set_threads()
        t_start = time.time()
        dqn_cfg = DQNConfig(lr=self.lr, learning_starts=self.learning_starts)
        learner = DQNLearner(OBS_DIM, N_ACTIONS, dqn_cfg, seed=self.seed)
        policy = QEvaluator(learner.q)
        rng = np.random.default_rng(self.seed)
        env = AveLunarLander(solo=True, max_steps=self.max_steps)
        obs, _ = env.reset(seed=self.seed)  # later resets continue the env's seeded RNG
        outcomes: list[str] = []
        evals: list[dict] = []
        best = {"success": -1.0}
        best_net: DuelingQNet | None = None
        losses: list[float] = []
        returns = [0.0]  # baselines' episode_rewards: the last one is the episode in flight
        checks: list[dict] = []
        ends: list[list] = []  # [step, return] of each ended episode (checks' record)
        bar = tqdm(range(self.steps), desc="train-pilot", mininterval=2.0, smoothing=0.05)
        for step in bar:
            eps = linear_schedule(
                1.0, self.final_epsilon, int(self.exploration_fraction * self.steps), step
            )
            action = int(rng.integers(N_ACTIONS)) if rng.random() < eps else policy.greedy(obs)
            next_obs, reward, terminated, truncated, info = env.step(action)
            # Bootstrap through truncation (timeout) but not through a real episode end.
            learner.buffer.add(obs, action, reward, next_obs, terminated)
            obs = next_obs
            returns[-1] += float(reward)
            if terminated or truncated:
                outcomes.append(info["outcome"])
                ends.append([step, returns[-1]])
                returns.append(0.0)
                obs, _ = env.reset()
                recent = outcomes[-100:]
                bar.set_postfix(
                    episode=len(outcomes),
                    success=f"{recent.count('success') / len(recent):.2f}",
                    eps=f"{eps:.2f}",
                    loss=f"{np.mean(losses[-1000:]) if losses else 0:.3f}",
                )
            if step >= self.learning_starts:
                losses.append(learner.update())
            if (
                self.selection == "mean_reward" and step > self.learning_starts
                and len(returns) > 100 and step % self.checkpoint_every == 0
            ):  # fmt: skip
                mean100 = round(float(np.mean(returns[-101:-1])), 1)
                kept = not checks or mean100 > max(c["mean_100_return"] for c in checks)
                checks.append({"step": step, "mean_100_return": mean100, "kept": kept})
                if kept:
                    best = {**checks[-1], "selection": "mean_reward"}
                    best_net = copy.deepcopy(learner.q)
                    self._write(best_net, best, evals, outcomes, t_start, None, (checks, ends))
            if (step + 1) % self.eval_every == 0 or step + 1 == self.steps:
                counts = evaluate_solo_pilot(
                    learner.q, self.eval_episodes, PILOT_SELECT_SEED, self.max_steps
                )
                success = counts.get("success", 0) / self.eval_episodes
                evals.append({"step": step + 1, "success": success, "outcomes": counts})
                kept = self.selection == "evaluation" and success > best["success"]
                if kept:
                    best = evals[-1]
                    best_net = copy.deepcopy(learner.q)
                    self._write(best_net, best, evals, outcomes, t_start, final=None)
                if self.selection == "evaluation":
                    note = " (kept)" if kept else f" (best {best['success']:.2f} @ {best['step']})"
                else:
                    note = ""
                tqdm.write(f"eval step {step + 1}: success {success:.2f} {counts}{note}")
        if best_net is None:  # --selection mean_reward and no check ever passed
            best = {"step": self.steps, "selection": "mean_reward: no check, the last weights"}
            best_net = copy.deepcopy(learner.q)
        test = evaluate_solo_pilot(best_net, self.test_episodes, PILOT_TEST_SEED, self.max_steps)
        final = {
            "step": best["step"],
            "episodes": self.test_episodes,
            "seed0": PILOT_TEST_SEED,
            "success": test.get("success", 0) / self.test_episodes,
            "outcomes": test,
        }
        digest = self._write(best_net, best, evals, outcomes, t_start, final, (checks, ends))
        why = (
            f"selection success {best['success']:.2f}"
            if self.selection == "evaluation"
            else f"mean return of 100 episodes {best.get('mean_100_return', 'n/a')}"
        )
        print(
            f"kept step {best['step']}: {why}, "
            f"test success {final['success']:.2f} on {self.test_episodes} fresh episodes; "
            f"wrote {self.out} (sha256 {digest[:12]}) and {manifest_path(self.out)}"
        )

    def _write(self, net, best, evals, outcomes, t_start, final, checks=None) -> str:
        manifest = {
            "kind": "full_pilot",
            "command": command_line(),
            "code_version": startup_git_version(),
            "config": asdict(self),
            "dqn": DQNConfig(lr=self.lr, learning_starts=self.learning_starts).to_dict(),
            "obs_dim": OBS_DIM,
            "env": {"solo": True, "max_steps": self.max_steps},
            "selected": best,
            "selection_seed0": PILOT_SELECT_SEED,
            "evaluations": evals,
            "test": final,  # None while training runs (the file is rewritten at each new best)
            "train_episodes": len(outcomes),
            "train_success_rate": outcomes.count("success") / max(len(outcomes), 1),
            **(
                {"mean_reward_checks": checks[0], "episode_ends": checks[1]}
                if checks is not None and self.selection == "mean_reward"
                else {}
            ),
            "wall_seconds": round(time.time() - t_start, 1),
        }
        return save_qnet(self.out, net, manifest)
