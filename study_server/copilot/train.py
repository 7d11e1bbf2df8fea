"""``pretrain``: a copilot trained with a simulated pilot, and the episode loop and frozen
evaluations that ``simulate`` and ``sweep`` share (``train-pilot``, the full pilot:
``copilot.train_pilot``). cleanrl ``dqn.py`` style: a typed config, one flat loop.
"""

from __future__ import annotations

import copy
import itertools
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
from study_server.copilot.checkpoint import command_line, manifest_path
from study_server.copilot.dqn import DQNConfig
from study_server.copilot.episode import ControlSpec, Episode
from study_server.copilot.full_pilot import make_pilot
from study_server.copilot.step_selection import StepRewardSelection
from study_server.lander.empowerment import EmpowermentBonus, EmpowermentConfig
from study_server.lander.env import AveLunarLander
from study_server.lander.pilots import Pilot
from study_server.original_modes import OriginalModes
from study_server.paths import CHECKPOINTS, FULL_PILOT
from study_server.provenance import startup_git_version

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
    step_budget: int | None = None,
    rule: StepRewardSelection | None = None,
) -> dict:
    """One episode of ``pilot`` (+ ``copilot`` sharing control by ``spec``); optionally learns.

    The step is ``copilot.episode.Episode``'s, as in live play; this adds the learning: with
    ``learn``, each transition goes to the replay buffer as soon as it is complete, and one
    gradient step follows every env step once the buffer holds ``learning_starts`` transitions
    (counted over the copilot's whole life). ``bonus`` is ``spec.bonus(seed)``, made once per
    run so its rollouts' random stream goes on across episodes. ``spec.original`` may switch on
    the original code's pilot double query (with a copilot), its never-cleared histories (the
    copilot's in training, ``learn``; the pilot's always) and, with ``learn``, its history of the
    env's own queries (the first of the two). ``step_budget``: stop after this many steps even
    mid-episode (outcome "budget_end"; ``OriginalModes.budget``). ``rule``: the original's
    checkpoint rule, told each step's copilot reward after its gradient step.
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
    # ORIGINAL MODE (history_source = env_query): in training the history holds the env's query.
    env_history = learn and modes.history_source == "env_query" and copilot is not None
    losses: list[float] = []
    landed = False
    while True:
        first = None
        for _ in range(extra_queries):
            first = pilot.act(episode.obs)
        history_action = first if env_history else None
        # The pilot's query for control sharing.
        step = episode.step(pilot.act(episode.obs), history_action=history_action)
        landed = bool(episode.info["landed"])
        if copilot is not None and learn:
            for transition in episode.new_transitions():
                copilot.add_transition(*transition)
            if len(copilot.learner.buffer) >= learning_starts:
                losses.append(copilot.train_step())
        if rule is not None and copilot is not None:
            rule.after_step(float(step.copilot_reward), step.ended, copilot.learner.q)
        cut = step_budget is not None and step.t + 1 >= step_budget and not step.ended
        if step.ended or cut:
            steps = step.t + 1
            sums = episode.totals()
            ret = sums.env_return if copilot is None else sums.copilot_return
            return {
                "outcome": "budget_end" if cut else step.outcome,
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
    checkpoint_every: int = 10_000
    """--original.selection mean_step_reward: env steps between its checks (the original's
    checkpoint_freq, 10,000)."""
    original: OriginalModes = field(default_factory=OriginalModes)
    """The original code's behaviours to reproduce (issue 14's ablation; the defaults: none).
    Recorded in the manifest's config, so in the sweep's cache key."""
    quiet: bool = False
    """No progress bar."""

    def resolved_alpha(self) -> float:
        return DEFAULT_ALPHA[self.pilot] if self.alpha is None else self.alpha

    def step_budget(self) -> int | None:
        """The exact env steps of an --original.budget env_steps training (None: episodes)."""
        if not self.original.env_step_budget:
            return None
        return self.steps if self.steps is not None else self.episodes * self.max_steps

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
        # ORIGINAL MODE (selection = mean_step_reward): the original's checkpoint rule.
        rule = None
        if self.original.step_reward_selection:
            rule = StepRewardSelection(self.checkpoint_every, self.learning_starts)
        budget = self.step_budget()  # ORIGINAL MODE (budget = env_steps): exact env steps
        key = resume.fingerprint(self._resume_config()) if self.resume_file else ""
        loop = self.resume_file and resume.load(self.resume_file, key, copilot, pilot, bonus)
        first = 0
        if loop:
            episodes, total_steps = loop["episodes"], loop["total_steps"]
            selection, best, first = loop["selection"], loop["best"], loop["next_episode"]
            if rule is not None:
                rule = StepRewardSelection.from_state(loop["rule"])
            t_start = time.time() - loop["elapsed"]
            print(f"{self.resume_file}: going on from episode {first}", flush=True)
        bar = tqdm(
            range(first, self.episodes) if budget is None else itertools.count(first),
            desc=f"pretrain {self.pilot} c_emp={self.c_emp}", mininterval=2.0,
            disable=self.quiet, initial=first, total=self.episodes if budget is None else None,
        )  # fmt: skip
        for ep in bar:
            rec = run_copilot_episode(
                env, pilot, copilot, spec,
                env_seed=episode_seed(self.seed, ep, TRAIN_STREAM, 0),
                pilot_seed=episode_seed(self.seed, ep, TRAIN_STREAM, 1),
                bonus=bonus, learn=True, learning_starts=self.learning_starts,
                step_budget=None if budget is None else budget - total_steps, rule=rule,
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
            if budget is None:
                last = ep + 1 == self.episodes or (
                    self.steps is not None and total_steps >= self.steps
                )
            else:
                last = total_steps >= budget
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
            kept = best[2] if best is not None else None
            if rule is not None:  # the original's rule selects; evaluations are only recorded
                kept = rule.best_weights
            if last and kept is not None:
                copilot.learner.q.load_state_dict(kept)
                copilot.learner.sync_target()
                copilot._sha256 = None
            if write and (last or (ep + 1) % self.save_every == 0):
                manifest = self._manifest(pilot, copilot, episodes, total_steps, t_start, last)
                manifest["selection"] = self._selection(selection, best, rule)
                copilot.save(self.out, manifest)
            if self.resume_file and not last and (ep + 1) % self.save_every == 0:
                state = {
                    "next_episode": ep + 1, "episodes": episodes, "total_steps": total_steps,
                    "selection": selection, "best": best, "elapsed": time.time() - t_start,
                    "rule": None if rule is None else rule.state(),
                }  # fmt: skip
                self._save_resume(key, state, copilot, pilot, bonus)
            if last:
                break
        if self.resume_file:
            Path(self.resume_file).unlink(missing_ok=True)
        manifest = self._manifest(pilot, copilot, episodes, total_steps, t_start, True)
        manifest["selection"] = self._selection(selection, best, rule)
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

    def _selection(self, selection: list[dict], best, rule=None) -> dict:
        """What the manifest says about checkpoint selection."""
        if rule is not None:
            out = rule.manifest()
            if self.eval_every > 0:  # run and recorded, selecting nothing
                out["evaluations"] = selection
            return out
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
