"""The original code's pretraining switches (issue 29): its checkpoint rule, its env-step budget,
its history of the env's own pilot queries, terminal timeouts in a real training, and the grid of
the arm with every switch on (analysis/sweeps/original-all.toml)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from helpers import REPO

from study_server.copilot.agent import Copilot
from study_server.copilot.dqn import DQNConfig
from study_server.copilot.full_pilot import make_pilot
from study_server.copilot.observation import OBS_DIM
from study_server.copilot.step_selection import StepRewardSelection
from study_server.copilot.sweep_grid import GridError, load_grid, parse_grid
from study_server.copilot.train import PretrainConfig, control_spec, run_copilot_episode
from study_server.copilot.training_key import code_inputs, training_inputs
from study_server.lander.env import N_ACTIONS, AveLunarLander
from study_server.lander.pilots import NoisyPilot
from study_server.original_modes import OriginalModes
from study_server.paths import FULL_PILOT

torch.set_num_threads(1)
ALL_ON = OriginalModes(
    rollouts="in_place_original", pilot_queries_per_step=2, timeouts="terminal",
    history_reset=False, full_pilot_epsilon=0.02, selection="mean_step_reward",
    history_source="env_query", budget="env_steps",
)  # fmt: skip


class _Net:
    """Stands for the Q-network the rule copies: its state_dict is the step it was taken at."""

    def __init__(self) -> None:
        self.t = -1

    def state_dict(self) -> dict:
        return {"t": self.t}


def _original_loop(rewards, dones, every: int, learning_starts: int) -> tuple[list, int | None]:
    """ave:policies/co_pilot.py's bookkeeping and checkpoint test, statement by statement
    (:241, :244, :271, :277, :289-296), over given per-step rewards and episode ends."""
    episode_rewards, saved, checks, kept_t = [0.0], None, [], None
    for t, (rew, done) in enumerate(zip(rewards, dones, strict=True)):
        episode_rewards[-1] += rew
        if done:
            episode_rewards.append(0.0)
        episode_rewards.append(0.0)
        mean_100ep_reward = round(np.mean(episode_rewards[-101:-1]), 1)
        num_episodes = len(episode_rewards)
        if t > learning_starts and num_episodes > 100 and t % every == 0:
            kept = saved is None or mean_100ep_reward > saved
            checks.append(
                {"step": t, "mean_100_step_reward": float(mean_100ep_reward), "kept": kept}
            )
            if kept:
                saved, kept_t = mean_100ep_reward, t
    return checks, kept_t


def test_the_step_reward_rule_is_the_originals_bookkeeping():
    rng = np.random.default_rng(0)
    n = 5000
    # Shaping-sized rewards, a rare +-100 terminal step, episodes of 30-300 steps.
    dones = np.zeros(n, dtype=bool)
    ends = np.cumsum(rng.integers(30, 300, size=60))
    dones[ends[ends < n]] = True
    rewards = rng.normal(-0.5, 2.0, size=n)
    rewards[dones] = rng.choice([-100.0, 100.0], size=int(dones.sum()), p=[0.7, 0.3])
    want_checks, want_t = _original_loop(rewards.tolist(), dones.tolist(), 250, 1000)
    rule, net = StepRewardSelection(250, 1000), _Net()
    for t, (r, d) in enumerate(zip(rewards.tolist(), dones.tolist(), strict=True)):
        net.t = t
        rule.after_step(r, d, net)
    assert rule.checks == want_checks and len(want_checks) == (n - 1) // 250 - 4
    assert rule.best_step == want_t and rule.best_weights == {"t": want_t}
    assert any(not c["kept"] for c in want_checks) and sum(c["kept"] for c in want_checks) > 1
    again = StepRewardSelection.from_state(rule.state())
    assert vars(again) == vars(rule)
    with pytest.raises(ValueError, match="checkpoint_every must be at least 1"):
        StepRewardSelection(0, 10)


def _tiny(**original) -> PretrainConfig:
    return PretrainConfig(
        pilot="laggy", c_emp=0.0, episodes=50, steps=700, max_steps=90, learning_starts=60,
        checkpoint_every=100, seed=4, quiet=True, full_pilot=str(FULL_PILOT),
        original=OriginalModes(**original),
    )  # fmt: skip


def test_a_pretraining_keeps_the_weights_of_its_best_step_check_and_runs_its_exact_budget():
    """With the original's rule and budget, the kept weights are those of the step the last
    passing check was at: bit for bit the last weights of the same training cut one step after
    it (the budget ends a training mid-episode, at exactly its steps)."""
    cfg = _tiny(selection="mean_step_reward", budget="env_steps")
    copilot, manifest = cfg.train(write=False)
    assert manifest["env_steps"] == 700 and manifest["episodes"][-1]["outcome"] == "budget_end"
    sel = manifest["selection"]
    assert [c["step"] for c in sel["checks"]] == [100 * k for k in range(1, 7)]
    kept = [c for c in sel["checks"] if c["kept"]]
    assert sel["selected_step"] == kept[-1]["step"]
    assert sel["selected_mean_100_step_reward"] == kept[-1]["mean_100_step_reward"]
    cut = replace(cfg, steps=sel["selected_step"] + 1, original=OriginalModes(budget="env_steps"))
    _, at_kept = cut.train(write=False)
    assert at_kept["env_steps"] == sel["selected_step"] + 1
    assert at_kept["checkpoint_sha256"] == manifest["checkpoint_sha256"]
    # Clean (episodes, --steps stops after the episode that reaches it): more than 700 steps.
    _, clean = _tiny().train(write=False)
    assert clean["env_steps"] > 700 and clean["selection"] == {"method": "last weights"}
    assert all(e["outcome"] != "budget_end" for e in clean["episodes"])


class _Recording(NoisyPilot):
    """The real Noisy pilot, keeping each answer it gives (in query order)."""

    answers: list[int]

    def act(self, obs: np.ndarray) -> int:
        action = super().act(obs)
        self.answers.append(action)
        return action


def _newest(copilot_obs: np.ndarray) -> list[int]:
    """The newest history slot of each 129-dim observation, as an action."""
    return [int(np.argmax(row[OBS_DIM : OBS_DIM + N_ACTIONS])) for row in copilot_obs]


@pytest.mark.parametrize("learn", [True, False], ids=["training", "evaluation"])
def test_the_env_query_history_holds_the_first_of_the_two_queries_in_training(learn):
    full = make_pilot("full", FULL_PILOT, seed=0)
    modes = OriginalModes(pilot_queries_per_step=2, history_source="env_query")
    pilot = _Recording(full, seed=3)  # type: ignore[arg-type]
    pilot.answers = []
    copilot = Copilot(seed=0, dqn=DQNConfig(learning_starts=10**9))
    env = AveLunarLander(max_steps=60)
    spec = control_spec(0.3, original=modes)
    arrays: list[dict] = []
    import study_server.copilot.train as train

    episode_class = train.Episode

    class Keep(episode_class):  # the real Episode, its columns kept for the test
        def step(self, *a, **k):
            out = super().step(*a, **k)
            if self.ended:
                arrays.append(self.arrays())
            return out

    train.Episode = Keep
    try:
        run_copilot_episode(env, pilot, copilot, spec, 5, 6, learn=learn, learning_starts=10**9)
    finally:
        train.Episode = episode_class
    (cols,) = arrays
    first, second = pilot.answers[0::2], pilot.answers[1::2]
    assert cols["human_action"].tolist() == second  # control sharing gets the second query
    assert first != second  # Noisy's draws differ: the test can tell the slots apart
    assert _newest(cols["copilot_obs"]) == (first if learn else second)
    with pytest.raises(ValueError, match="needs pilot_queries_per_step = 2"):
        OriginalModes(history_source="env_query")


def test_terminal_timeouts_are_stored_done_in_a_real_pretraining():
    for timeouts, done in (("truncate", False), ("terminal", True)):
        cfg = replace(_tiny(timeouts=timeouts), pilot="noop", episodes=3, steps=None, max_steps=15)
        copilot, manifest = cfg.train(write=False)
        ends = [e for e in manifest["episodes"] if e["outcome"] == "timeout"]
        assert ends and all(e["steps"] == (14 if done else 15) for e in ends)
        buf = copilot.learner.buffer
        discounts = buf.data[: buf.size, -1]
        # Each timeout's transition is its episode's last: gamma (1 - done) is 0 only there.
        at_ends = np.cumsum([e["steps"] for e in manifest["episodes"]]) - 1
        timeouts_at = [i for i, e in zip(at_ends, manifest["episodes"], strict=True)
                       if e["outcome"] == "timeout"]  # fmt: skip
        assert all((float(discounts[i]) == 0.0) is done for i in timeouts_at)


def test_the_all_at_once_grid_has_every_switch_on_per_seed_pilots_and_paired_order():
    configs = load_grid(REPO / "analysis/sweeps/original-all.toml")
    assert all(c.original == ALL_ON and c.eval_every == 0 and c.episodes == 500 for c in configs)
    assert all(c.step_budget() == 500_000 for c in configs)
    order = [(c.pilot, c.seed, c.c_emp) for c in configs]
    want = [("noisy", s, c) for s in range(6) for c in (0.001, 0.0)]
    assert order == want + [("laggy", s, c) for s in range(4) for c in (0.001, 0.0)]
    for c in configs:
        assert c.full_pilot == f"docs/results/original-full-pilots/full_pilot_s{c.seed}.pt"
        assert (REPO / c.full_pilot).exists()
    assert set(ALL_ON.changed()) == set(vars(OriginalModes()))  # every switch, none left out
    assert ALL_ON.tag().endswith("eps0.02-stepmean-envq-stepbudget")
    with pytest.raises(GridError, match=r"^x.toml: grid: history_source = env_query needs"):
        parse_grid({"grid": {"original.history_source": ["env_query"]}}, "x.toml")


def test_the_check_interval_is_in_the_key_only_with_the_rule():
    code = code_inputs()

    def key(cfg):
        return training_inputs(cfg, code, "x")

    assert key(replace(_tiny(), checkpoint_every=5)) == key(_tiny())
    ruled = _tiny(selection="mean_step_reward")
    assert key(replace(ruled, checkpoint_every=5)) != key(ruled) != key(_tiny())
    for modes in ({"history_source": "env_query", "pilot_queries_per_step": 2},
                  {"budget": "env_steps"}):  # fmt: skip
        assert key(_tiny(**modes)) != key(_tiny())


def test_the_grids_simulate_command_finds_the_sweeps_trainings_by_their_keys():
    """The simulate command in original-all.toml's header (its flags parsed as the CLI does)
    asks for exactly the sweep's trainings, seed by seed on that seed's full pilot."""
    import shlex

    import tyro

    from study_server.copilot.simulate import SimulateConfig
    from study_server.provenance import sha256_file

    header = (REPO / "analysis/sweeps/original-all.toml").read_text().split("\n[base]")[0]
    lines = [ln.removeprefix("#").strip().rstrip("\\").strip() for ln in header.splitlines()]
    start = next(i for i, ln in enumerate(lines) if ln.startswith("study-server simulate"))
    end = next(i for i in range(start, len(lines)) if "--out" in lines[i])
    argv = shlex.split(" ".join(lines[start : end + 1]))[2:]
    sim = tyro.cli(SimulateConfig, args=argv)
    assert sim.original == ALL_ON
    code = code_inputs()
    grid = [c for c in load_grid(REPO / "analysis/sweeps/original-all.toml") if c.pilot == "noisy"]
    wanted = [("noisy", k, c, s) for s in sim.seeds for k, c in (("emp", 0.001), ("noemp", 0.0))]
    asked = sim.train_configs(wanted)
    assert len(asked) == len(grid) == 12
    for a, g in zip(asked, grid, strict=True):
        assert a.full_pilot == g.full_pilot.replace("{seed}", str(g.seed))
        sha = sha256_file(REPO / g.full_pilot)
        assert training_inputs(a, code, sha) == training_inputs(g, code, sha)
