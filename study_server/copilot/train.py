"""Training commands: ``train-pilot`` (the full pilot) and ``pretrain`` (a copilot with a simulated
pilot). cleanrl ``dqn.py`` style: a typed config, one flat loop per command.
"""

from __future__ import annotations

import copy
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from study_server.copilot import resume
from study_server.copilot.agent import Copilot
from study_server.copilot.checkpoint import command_line, manifest_path, save_qnet
from study_server.copilot.dqn import DQNConfig, DQNLearner
from study_server.copilot.episode import ControlSpec, Episode
from study_server.copilot.full_pilot import make_pilot
from study_server.copilot.network import DuelingQNet, QEvaluator
from study_server.lander.empowerment import EmpowermentBonus, EmpowermentConfig
from study_server.lander.env import N_ACTIONS, OBS_DIM, AveLunarLander
from study_server.lander.pilots import Pilot
from study_server.original_modes import OriginalModes
from study_server.paths import CHECKPOINTS, FULL_PILOT
from study_server.provenance import startup_git_version

# Seeds of the episodes that select the full pilot's checkpoint, and disjoint ones for the
# figure we report (selecting and reporting on the same episodes would overstate its skill).
PILOT_SELECT_SEED = 1_000_000
PILOT_TEST_SEED = 2_000_000
# alpha (pilot tolerance) per simulated pilot, from the original's simulation configs.
DEFAULT_ALPHA = {"noop": 0.0, "laggy": 0.7, "noisy": 0.3, "sensor": 0.1, "full": 1.0}
# Streams of per-episode seeds, so that training and evaluation episodes never share one.
TRAIN_STREAM, EVAL_STREAM = 0, 1
# Pretraining selects its checkpoint on episodes of its own stream, never on simulate's
# evaluation episodes (that would select on the test set).
SELECT_STREAM = 2


def episode_seed(seed: int, episode: int, stream: int, role: int) -> int:
    """A reproducible seed for one episode's env (role 0) or pilot (role 1)."""
    return int(np.random.SeedSequence([seed, stream, episode, role]).generate_state(1)[0])


def set_threads() -> None:
    # Batch-32 matmuls are far too small to gain from intra-op threads (they cost more in
    # synchronisation than they save), and the cores are assumed shared with other trainings
    # and sessions: one thread per training process.
    torch.set_num_threads(1)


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


def control_spec(
    alpha: float,
    c_emp: float = 0.0,
    empowerment: EmpowermentConfig | None = None,
    original: OriginalModes | None = None,
) -> ControlSpec:
    """A simulated pilot's ControlSpec: it always acts, so ``alpha`` holds at every step."""
    return ControlSpec(
        alpha=alpha, c_emp=c_emp, empowerment=empowerment or EmpowermentConfig(),
        original=original or OriginalModes(),
    )  # fmt: skip


def run_copilot_episode(
    env: AveLunarLander,
    pilot: Pilot,
    copilot: Copilot | None,
    spec: ControlSpec,
    env_seed: int,
    pilot_seed: int,
    bonus: EmpowermentBonus | None = None,
    learn: bool = False,
    learning_starts: int = 0,
) -> dict:
    """One episode of ``pilot`` (+ ``copilot`` sharing control by ``spec``); optionally learns.

    The step is ``copilot.episode.Episode``'s, as in live play; this adds the learning: with
    ``learn``, each transition goes to the replay buffer as soon as it is complete, and one
    gradient step follows every env step once the buffer holds ``learning_starts`` transitions
    (counted over the copilot's whole life). ``bonus`` is ``spec.bonus(seed)``, made once per
    run so its rollouts' random stream goes on across episodes. ``spec.original`` may switch on
    the original code's pilot double query (with a copilot), and its never-cleared histories (the
    copilot's in training, ``learn``; the pilot's always).
    """
    modes = spec.original
    obs, _ = env.reset(seed=env_seed)
    pilot.reset(seed=pilot_seed, keep_memory=not modes.history_reset)
    keep_history = learn and not modes.history_reset
    episode = Episode(
        env, obs, copilot, spec if copilot is not None else None, bonus, keep_history=keep_history
    )
    # The original asked the pilot once more per step where a copilot shared control, first, and
    # discarded that answer (OriginalModes.pilot_queries_per_step).
    extra_queries = modes.pilot_queries_per_step - 1 if copilot is not None else 0
    losses: list[float] = []
    landed = False
    while True:
        for _ in range(extra_queries):
            pilot.act(episode.obs)
        step = episode.step(pilot.act(episode.obs))  # the pilot's query for control sharing
        landed = bool(episode.info["landed"])
        if copilot is not None and learn:
            for transition in episode.new_transitions():
                copilot.add_transition(*transition)
            if len(copilot.learner.buffer) >= learning_starts:
                losses.append(copilot.train_step())
        if step.ended:
            steps = step.t + 1
            sums = episode.totals()
            ret = sums.env_return if copilot is None else sums.copilot_return
            return {
                "outcome": step.outcome,
                "landed": landed,
                "steps": steps,
                "return": round(ret, 3),
                "mean_bonus": round(sums.bonus_sum / max(steps - 1, 1), 6),
                "override_rate": round(sums.overrides / steps, 4),
                "loss": float(np.mean(losses)) if losses else None,
            }


def evaluate_with_copilot(
    pilot: Pilot,
    copilot: Copilot | None,
    alpha: float,
    episodes: int,
    seed: int,
    max_steps: int = 1000,
    stream: int = EVAL_STREAM,
    original: OriginalModes | None = None,
) -> list[dict]:
    """Frozen evaluation: ``episodes`` episodes on evaluation seeds, no learning, no bonus.

    ``original``: the original code's behaviours that act in an evaluation (the double query,
    the Laggy pilot's memory, the step limit of terminal timeouts); its rollouts need a bonus,
    which evaluations never compute.
    """
    modes = original or OriginalModes()
    env = AveLunarLander(solo=False, max_steps=modes.step_limit(max_steps))
    spec = control_spec(alpha, original=modes)
    return [
        run_copilot_episode(
            env, pilot, copilot, spec,
            env_seed=episode_seed(seed, i, stream, 0),
            pilot_seed=episode_seed(seed, i, stream, 1),
        )
        for i in range(episodes)
    ]  # fmt: skip


# PretrainConfig's fields that say where a training writes and how it reports, never what it
# computes (left out of a resume file's fingerprint and of the sweep's cache key).
WHERE_IT_WRITES = ("out", "quiet", "save_every", "resume_file")


@dataclass
class PretrainConfig:
    """Pretrain a copilot with a simulated pilot (non-solo env: the pad is not in its reward)."""

    pilot: Literal["laggy", "noisy", "noop", "sensor", "full"] = "laggy"
    """Simulated pilot to train with."""
    c_emp: float = 0.001
    """Empowerment bonus coefficient (0 = the no-emp copilot; the study's emp copilot: 0.001)."""
    episodes: int = 500
    """Training episodes (the paper: 500)."""
    seed: int = 0
    """Seed of the network init, replay sampling, the episodes' envs and pilots, the bonus."""
    out: str = str(CHECKPOINTS / "copilot.pt")
    """Checkpoint path; the JSON manifest goes beside it (x.pt -> x.json)."""
    estimator: Literal["pooled", "trace"] = "pooled"
    """Empowerment estimator: pooled (the paper's literal formula) or trace (var_x + var_y)."""
    alpha: float | None = None
    """Pilot tolerance for control sharing; default per pilot: noop 0, laggy 0.7, noisy 0.3,
    sensor 0.1."""
    full_pilot: str = str(FULL_PILOT)
    """Full-pilot checkpoint (the laggy and noisy pilots degrade it)."""
    max_steps: int = 1000
    """Episode step limit (1000 in simulation, 500 in the human study)."""
    steps: int | None = None
    """Optional cap on total env steps (stops after the episode that reaches it)."""
    lr: float = 1e-3
    """Adam learning rate."""
    learning_starts: int = 1000
    """Transitions in the buffer before the first gradient step."""
    n_rollouts: int = 10
    """Empowerment: random rollouts per step."""
    horizon: int = 5
    """Empowerment: rollout length."""
    settled_velocity_iterations: int = 10
    """Empowerment: Box2D velocity iterations of rollouts from settled flight (180 = the stock
    physics everywhere, as the copilots made before this option were trained)."""
    save_every: int = 50
    """Also write the checkpoint and manifest every this many episodes (a killed run keeps them)."""
    resume_file: str | None = None
    """Also save the training's whole state here every --save-every episodes, and go on from it
    when it is there at the start (a killed run then loses at most --save-every episodes; the
    result is bit for bit the uninterrupted run's); removed when the training ends. A file of
    other settings or code is refused."""
    eval_every: int = 0
    """Every this many episodes, a frozen greedy evaluation with the same pilot; the best
    evaluated weights are the ones written at the end (0 = keep the last weights). Plain DQN
    oscillates on this task, so the last weights are often not the best ones."""
    eval_episodes: int = 50
    """Episodes per selection evaluation (seeds disjoint from training and from simulate's)."""
    original: OriginalModes = field(default_factory=OriginalModes)
    """The original code's behaviours to reproduce (issue 14's ablation; the defaults: none).
    Recorded in the manifest's config, so in the sweep's cache key."""
    quiet: bool = False
    """No progress bar."""

    def resolved_alpha(self) -> float:
        return DEFAULT_ALPHA[self.pilot] if self.alpha is None else self.alpha

    def dqn(self) -> DQNConfig:
        return DQNConfig(lr=self.lr, learning_starts=self.learning_starts)

    def control(self) -> ControlSpec:
        """How the copilot shares control and is rewarded while it trains."""
        return control_spec(
            self.resolved_alpha(),
            self.c_emp,
            EmpowermentConfig(
                n_rollouts=self.n_rollouts, horizon=self.horizon, estimator=self.estimator,
                settled_velocity_iterations=self.settled_velocity_iterations,
            ),
            self.original,
        )  # fmt: skip

    def train(self, write: bool = True) -> tuple[Copilot, dict]:
        """Train; returns the copilot and its manifest (written beside --out with ``write``)."""
        set_threads()
        t_start = time.time()
        alpha = self.resolved_alpha()
        needs_full = self.pilot in ("laggy", "noisy", "full")
        pilot = make_pilot(
            self.pilot, self.full_pilot if needs_full else None, self.seed,
            self.original.full_pilot_epsilon,
        )  # fmt: skip
        copilot = Copilot(seed=self.seed, dqn=self.dqn())
        spec = self.control()
        bonus = spec.bonus(self.seed)
        env = AveLunarLander(solo=False, max_steps=self.original.step_limit(self.max_steps))
        episodes: list[dict] = []
        total_steps = 0
        manifest: dict = {}
        selection: list[dict] = []
        best: tuple[float, int, dict] | None = None  # (success, episodes trained, weights)
        key = resume.fingerprint(self._resume_config()) if self.resume_file else ""
        loop = self.resume_file and resume.load(self.resume_file, key, copilot, pilot, bonus)
        first = 0
        if loop:
            episodes, total_steps = loop["episodes"], loop["total_steps"]
            selection, best, first = loop["selection"], loop["best"], loop["next_episode"]
            t_start = time.time() - loop["elapsed"]
            print(f"{self.resume_file}: going on from episode {first}", flush=True)
        bar = tqdm(
            range(first, self.episodes), desc=f"pretrain {self.pilot} c_emp={self.c_emp}",
            mininterval=2.0, disable=self.quiet, initial=first, total=self.episodes,
        )  # fmt: skip
        for ep in bar:
            rec = run_copilot_episode(
                env, pilot, copilot, spec,
                env_seed=episode_seed(self.seed, ep, TRAIN_STREAM, 0),
                pilot_seed=episode_seed(self.seed, ep, TRAIN_STREAM, 1),
                bonus=bonus, learn=True, learning_starts=self.learning_starts,
            )  # fmt: skip
            episodes.append(rec)
            total_steps += rec["steps"]
            recent = [e["outcome"] for e in episodes[-100:]]
            elapsed = time.time() - t_start
            bar.set_postfix(
                success=f"{recent.count('success') / len(recent):.2f}",
                steps=total_steps,
                sps=f"{total_steps / elapsed:.0f}",
            )
            last = ep + 1 == self.episodes or (self.steps is not None and total_steps >= self.steps)
            if self.eval_every > 0 and ((ep + 1) % self.eval_every == 0 or last):
                evals = evaluate_with_copilot(
                    pilot, copilot, alpha, self.eval_episodes, self.seed, self.max_steps,
                    stream=SELECT_STREAM, original=self.original,
                )  # fmt: skip
                success = sum(e["outcome"] == "success" for e in evals) / len(evals)
                selection.append({"episodes_trained": ep + 1, "success": success})
                if best is None or success > best[0]:
                    weights = copy.deepcopy(copilot.learner.q.state_dict())
                    best = (success, ep + 1, weights)
            if last and best is not None:
                copilot.learner.q.load_state_dict(best[2])
                copilot.learner.sync_target()
                copilot._sha256 = None
            if write and (last or (ep + 1) % self.save_every == 0):
                manifest = self._manifest(pilot, copilot, episodes, total_steps, t_start, last)
                manifest["selection"] = self._selection(selection, best)
                copilot.save(self.out, manifest)
            if self.resume_file and not last and (ep + 1) % self.save_every == 0:
                state = {
                    "next_episode": ep + 1, "episodes": episodes, "total_steps": total_steps,
                    "selection": selection, "best": best, "elapsed": time.time() - t_start,
                }  # fmt: skip
                self._save_resume(key, state, copilot, pilot, bonus)
            if last:
                break
        if self.resume_file:
            Path(self.resume_file).unlink(missing_ok=True)
        manifest = self._manifest(pilot, copilot, episodes, total_steps, t_start, True)
        manifest["selection"] = self._selection(selection, best)
        manifest["checkpoint_sha256"] = copilot.sha256
        return copilot, manifest

    def _resume_config(self) -> dict:
        """What a resume file must have been written with: every setting but where it writes."""
        return {k: v for k, v in asdict(self).items() if k not in WHERE_IT_WRITES}

    def _save_resume(self, key: str, state: dict, copilot, pilot, bonus) -> None:
        # Saving is what lets a killed run go on; failing to save must not stop the run itself.
        try:
            resume.save(self.resume_file, key, state, copilot, pilot, bonus)
        except Exception as e:
            warnings.warn(
                f"{self.resume_file}: cannot save the training's state ({e}); a killed run "
                "will start over",
                RuntimeWarning,
                stacklevel=2,
            )

    def _selection(self, selection: list[dict], best) -> dict:
        """What the manifest says about checkpoint selection."""
        if self.eval_every <= 0:
            return {"method": "last weights"}
        return {
            "method": f"best of frozen evaluations every {self.eval_every} episodes",
            "eval_episodes": self.eval_episodes,
            "stream": SELECT_STREAM,
            "evaluations": selection,
            "selected_episodes_trained": best[1] if best else None,
            "selected_success": best[0] if best else None,
        }

    def _manifest(self, pilot, copilot, episodes, total_steps, t_start, complete) -> dict:
        outcomes = [e["outcome"] for e in episodes]
        recent = outcomes[-100:]
        return {
            "kind": "copilot",
            "command": command_line(),
            "code_version": startup_git_version(),
            "seed": self.seed,
            "config": {**asdict(self), "alpha": self.resolved_alpha()},
            "dqn": self.dqn().to_dict(),
            "finetune_learning_starts": copilot.finetune_learning_starts,
            "obs_dim": copilot.learner.q.obs_dim,
            "env": {"solo": False, "max_steps": self.max_steps},
            "full_pilot_sha256": pilot.sha256,
            "complete": complete,
            "episodes_done": len(episodes),
            "env_steps": total_steps,
            "updates": copilot.learner.n_updates,
            "success_rate": outcomes.count("success") / max(len(outcomes), 1),
            "success_rate_last_100": recent.count("success") / max(len(recent), 1),
            "wall_seconds": round(time.time() - t_start, 1),
            "episodes": episodes,
        }

    def run(self) -> None:
        copilot, manifest = self.train(write=True)
        print(
            f"{manifest['episodes_done']} episodes, {manifest['env_steps']} steps, success "
            f"{manifest['success_rate']:.3f} (last 100: {manifest['success_rate_last_100']:.2f}); "
            f"wrote {self.out} (sha256 {copilot.sha256[:12]}) and {manifest_path(self.out)}"
        )
