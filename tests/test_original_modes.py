"""The original code's other behaviours as switches (study_server/original_modes.py, issue 14):
the double pilot query, the history kept across episodes, terminal timeouts, the full pilot's
epsilon, in training and in live play; in manifests, cache keys, grids and protocols (the
in-place rollouts: test_original_in_place.py).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import REPO

from study_server.copilot.agent import Copilot
from study_server.copilot.dqn import DQNConfig
from study_server.copilot.episode import ControlSpec, Episode
from study_server.copilot.sweep_grid import GridError, load_grid, parse_grid
from study_server.copilot.train import PretrainConfig, control_spec, run_copilot_episode
from study_server.copilot.training_key import code_inputs, training_inputs
from study_server.evaluation.simulation import SimulationRow, csv_bytes, read_rows
from study_server.evaluation.simulation_page import best_copilots
from study_server.lander.env import AveLunarLander
from study_server.lander.in_place import InPlaceBonus
from study_server.lander.pilots import LaggyPilot, NoopPilot
from study_server.original_modes import OriginalModes
from study_server.server.protocol import ProtocolError, load_protocol

torch.set_num_threads(1)


class CountingNoop(NoopPilot):
    """A Noop pilot that counts its queries (the pilot interface, not a stand-in for a copilot)."""

    def __init__(self) -> None:
        super().__init__(0)
        self.queries = 0

    def act(self, obs: np.ndarray) -> int:
        self.queries += 1
        return super().act(obs)


@pytest.mark.parametrize("queries", [1, 2])
def test_the_pilot_is_queried_twice_per_step_only_with_a_copilot(queries):
    spec = control_spec(0.0, original=OriginalModes(pilot_queries_per_step=queries))
    pilot = CountingNoop()
    rec = run_copilot_episode(AveLunarLander(max_steps=30), pilot, None, spec, 1, 2)
    assert pilot.queries == rec["steps"]  # alone: once, whatever the switch
    pilot = CountingNoop()
    copilot = Copilot(seed=0, dqn=DQNConfig(learning_starts=10**9))
    rec = run_copilot_episode(AveLunarLander(max_steps=30), pilot, copilot, spec, 1, 2)
    assert pilot.queries == queries * rec["steps"]


def test_double_query_makes_laggy_draw_its_lag_twice():
    """Between two executed actions a Laggy pilot asks the full pilot with about 1 - 0.85^2."""

    class Full:
        sha256 = None

        def reset(self, seed=None, keep_memory=False):
            pass

        def act(self, obs):
            return 4

    asked = {}
    for queries in (1, 2):
        laggy = LaggyPilot(Full(), seed=5)  # type: ignore[arg-type]
        spec = control_spec(1.0, original=OriginalModes(pilot_queries_per_step=queries))
        copilot = Copilot(seed=0, dqn=DQNConfig(learning_starts=10**9))
        steps = 0
        for ep in range(6):
            steps += run_copilot_episode(
                AveLunarLander(max_steps=400), laggy, copilot, spec, ep, ep
            )["steps"]
        asked[queries] = laggy.n_asked / steps
    assert asked[1] == pytest.approx(0.15, abs=0.04)
    assert asked[2] == pytest.approx(2 * 0.15, abs=0.06)


def test_history_kept_across_training_episodes_only_and_laggy_memory_everywhere():
    modes = OriginalModes(history_reset=False)
    spec = control_spec(0.0, original=modes)
    for learn, kept in ((True, True), (False, False)):
        copilot = Copilot(seed=0, dqn=DQNConfig(learning_starts=10**9))
        env = AveLunarLander(max_steps=5)
        run_copilot_episode(
            env, CountingNoop(), copilot, spec, 1, 2, learn=learn, learning_starts=10**9
        )
        obs, _ = env.reset(seed=3)
        episode = Episode(env, obs, copilot, spec, keep_history=learn and not modes.history_reset)
        episode.step(1)
        history = copilot.history.actions()
        assert history[0] == 1
        assert (history[1] is not None) == kept
    laggy = LaggyPilot(NoopPilot(0), seed=0)  # type: ignore[arg-type]
    laggy.prev = 3
    laggy.reset(seed=1, keep_memory=True)
    assert laggy.prev == 3
    laggy.reset(seed=1)
    assert laggy.prev is None


def test_terminal_timeouts_store_done_and_end_a_step_earlier():
    cases = ((OriginalModes(), 20, False), (OriginalModes(timeouts="terminal"), 19, True))
    for modes, steps, done in cases:
        spec = control_spec(0.0, original=modes)
        copilot = Copilot(seed=0, dqn=DQNConfig(learning_starts=10**9))
        env = AveLunarLander(max_steps=modes.step_limit(20))
        obs, _ = env.reset(seed=1)
        episode = Episode(env, obs, copilot, spec)
        while not episode.ended:
            step = episode.step(1)
        assert step.truncated and step.t + 1 == steps
        assert bool(episode.arrays()["done"][-1]) is done
        assert episode.new_transitions()[-1].done is done


def test_switches_are_in_the_manifest_and_the_cache_key():
    code = code_inputs()
    keys = {}
    for rollouts in ("shadow", "in_place_original"):
        for c_emp in (0.0, 0.001):
            cfg = PretrainConfig(c_emp=c_emp, original=OriginalModes(rollouts=rollouts))
            keys[rollouts, c_emp] = training_inputs(cfg, code, "x")
    # Without a bonus no rollout runs: one no-emp training for every rollouts mode.
    assert keys["shadow", 0.0] == keys["in_place_original", 0.0]
    assert keys["shadow", 0.001] != keys["in_place_original", 0.001]
    cfg = PretrainConfig(original=OriginalModes(history_reset=False))
    assert training_inputs(cfg, code, "x") != training_inputs(PretrainConfig(), code, "x")
    cfg = PretrainConfig(
        pilot="noop", c_emp=0.001, episodes=1, max_steps=20, quiet=True,
        original=OriginalModes(rollouts="in_place_contacts_restored"),
    )  # fmt: skip
    _, manifest = cfg.train(write=False)
    assert manifest["config"]["original"]["rollouts"] == "in_place_contacts_restored"
    assert "landed" in manifest["episodes"][0]


def test_the_full_pilot_epsilon_switch_acts_in_training_and_is_checked():
    cfg = PretrainConfig(
        pilot="laggy", c_emp=0.0, episodes=2, max_steps=60, learning_starts=30, quiet=True,
        original=OriginalModes(full_pilot_epsilon=0.3),
    )  # fmt: skip
    _, explored = cfg.train(write=False)
    _, greedy = replace(cfg, original=OriginalModes()).train(write=False)
    assert explored["config"]["original"]["full_pilot_epsilon"] == 0.3
    assert explored["episodes"] != greedy["episodes"]
    code = code_inputs()
    assert training_inputs(cfg, code, "x") != training_inputs(PretrainConfig(), code, "x")
    assert OriginalModes(full_pilot_epsilon=0.02).tag() == "eps0.02"
    assert OriginalModes(full_pilot_epsilon=0.02).label() == "full_pilot_epsilon=0.02"
    for bad in (-0.1, 1.5, True, "0.02", float("nan")):
        with pytest.raises(ValueError, match="full_pilot_epsilon must be a number in"):
            OriginalModes(full_pilot_epsilon=bad)


def test_grid_files_take_original_keys_and_several_grids():
    configs = parse_grid(
        {
            "base": {"episodes": 3, "original": {"timeouts": "terminal"}},
            "grid": [
                {"pilot": ["noisy"], "original": {"rollouts": ["shadow", "in_place_original"]}},
                {"pilot": ["laggy"], "original.pilot_queries_per_step": [2]},
            ],
        },
        "g",
    )
    assert [(c.pilot, c.original.rollouts, c.original.pilot_queries_per_step) for c in configs] == [
        ("noisy", "shadow", 1), ("noisy", "in_place_original", 1), ("laggy", "shadow", 2),
    ]  # fmt: skip
    assert all(c.original.timeouts == "terminal" and c.episodes == 3 for c in configs)
    with pytest.raises(GridError, match=r"^g: grid\[1\]\.original\.rollouts: item 1 must be one"):
        parse_grid({"grid": [{"seed": [0]}, {"original.rollouts": ["inplace"]}]}, "g")
    with pytest.raises(GridError, match=r"^g: base\.original\.queries: unknown key"):
        parse_grid({"base": {"original": {"queries": 2}}}, "g")
    ablation = load_grid(REPO / "analysis" / "sweeps" / "original.toml")
    swept = {(c.pilot, c.original.rollouts, c.original.pilot_queries_per_step) for c in ablation}
    assert swept == {
        (p, r, 1) for p in ("noisy", "laggy")
        for r in ("shadow", "in_place_original", "in_place_contacts_restored")
    } | {("laggy", "shadow", 2)}  # fmt: skip


PROTOCOL = (REPO / "protocols" / "smoke.toml").read_text()


def _protocol(tmp_path: Path, extra: str):
    path = tmp_path / "protocols" / "p.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(PROTOCOL + extra)
    return load_protocol(path, check_files=False, root=REPO)


def test_protocols_refuse_original_modes_unless_allowed(tmp_path):
    assert _protocol(tmp_path, "").original.is_clean
    with pytest.raises(ProtocolError) as e:
        _protocol(tmp_path, '\n[original]\nrollouts = "in_place_original"\n')
    msg = str(e.value)
    assert "\n" not in msg and msg.endswith(
        "original: rollouts=in_place_original is an original mode: set allow = true to study it"
    )
    p = _protocol(tmp_path, '\n[original]\nallow = true\nrollouts = "in_place_original"\n')
    spec = p.control(p.condition_names[0])
    assert spec.original.rollouts == "in_place_original"
    assert isinstance(replace(spec, c_emp=0.001).bonus(0), InPlaceBonus)
    for bad, says in (
        ('rollouts = "inplace"', "rollouts must be one of"),
        ("pilot_queries_per_step = 2", "read once per step"),
        ("history_reset = 1", "must be a boolean"),
        ("speed = 2", "unknown key"),
    ):
        with pytest.raises(ProtocolError, match=says):
            _protocol(tmp_path, f"\n[original]\nallow = true\n{bad}\n")


def _row(pilot, condition, seed, success, train_pilot=None, c_emp=None):
    return SimulationRow(
        pilot=pilot, condition=condition, seed=seed, episodes=100, success_pct=success,
        train_pilot=train_pilot, c_emp=c_emp, landing_pct=success, success_not_landing_pct=0.0,
    )  # fmt: skip


def test_paper_metric_picks_the_best_copilot_per_evaluation_pilot(tmp_path):
    rows = [
        _row("noisy", "noemp", 0, 10.0), _row("noisy", "noemp", 1, 20.0),
        _row("noisy", "noemp", 0, 30.0, "laggy"), _row("noisy", "noemp", 1, 20.0, "laggy"),
        _row("noisy", "emp", 0, 30.0, c_emp=0.001), _row("noisy", "emp", 1, 30.0, c_emp=0.001),
        _row("noisy", "emp", 0, 40.0, c_emp=0.01), _row("noisy", "emp", 1, 20.0, c_emp=0.01),
        _row("noisy", "emp", 0, 50.0, "laggy", 0.01), _row("noisy", "emp", 1, 0.0, "laggy", 0.01),
    ]  # fmt: skip
    best = {b.condition: b for b in best_copilots(rows)}
    assert (best["noemp"].train_pilot, best["noemp"].success_pct_mean) == ("laggy", 25.0)
    # emp: three groups tie at 30 on the mean; the pilot's own copilot, smaller c_emp, wins.
    assert (best["emp"].train_pilot, best["emp"].c_emp, best["emp"].candidates) == (
        "noisy", 0.001, 3,
    )  # fmt: skip
    path = tmp_path / "s.csv"
    path.write_bytes(csv_bytes(rows))
    assert read_rows(path) == rows


def test_live_play_runs_the_original_modes_as_training_does():
    """A protocol's original modes reach live play through the ControlSpec alone: the same
    seeded in-place, terminal-timeout episode through ``game_loop.run_episode`` and through
    training gives the same transitions, and the game differs from the clean one."""
    import threading

    from study_server.copilot.episode import transitions
    from study_server.copilot.full_pilot import make_pilot
    from study_server.server.game_loop import (
        AcceleratedClock,
        EpisodeSetup,
        PilotKeys,
        run_episode,
    )

    full = REPO / "checkpoints" / "full_pilot.pt"
    modes = OriginalModes(rollouts="in_place_original", timeouts="terminal")
    spec = ControlSpec(alpha=0.7, c_emp=0.001, original=modes)

    def copilot():
        return Copilot.load(REPO / "checkpoints" / "copilot_laggy_emp.pt", seed=0,
                            dqn=DQNConfig(learning_starts=10**9))  # fmt: skip

    def live(spec):
        env = AveLunarLander(max_steps=120)
        obs, _ = env.reset(seed=11)
        keys = PilotKeys(make_pilot("laggy", full, 0))
        keys.reset(12)
        setup = EpisodeSetup(
            key="b1e01a1", env=env, obs=obs, keys=keys, recorder=None, copilot=copilot(),
            spec=spec, bonus=spec.bonus(13),
        )  # fmt: skip
        return run_episode(setup, AcceleratedClock(), threading.Event()).transitions

    arrays = live(spec)
    cop = copilot()
    run_copilot_episode(
        AveLunarLander(max_steps=120), make_pilot("laggy", full, 0), cop, spec, 11, 12,
        bonus=spec.bonus(13), learn=True, learning_starts=10**9,
    )  # fmt: skip
    n = len(cop.learner.buffer)
    live_t = transitions(arrays)
    assert n == len(live_t)
    assert np.array_equal(cop.learner.buffer.obs[:n].numpy(), np.stack([t.obs for t in live_t]))
    assert np.array_equal(cop.learner.buffer.rewards[:n].numpy().ravel(),
                          np.array([t.reward for t in live_t], dtype=np.float32))  # fmt: skip
    clean = live(replace(spec, original=OriginalModes()))
    m = min(len(clean["obs"]), len(arrays["obs"]))
    assert not np.array_equal(clean["obs"][:m], arrays["obs"][:m])  # the game is perturbed


def test_a_training_finished_under_another_stem_is_found_by_its_key(tmp_path):
    """The ablation's sweep trains under sweep's names; simulate, pointed at the same folder,
    evaluates those trainings instead of training them again under its own names."""
    from study_server.copilot.sweep import run_trainings
    from study_server.copilot.training_key import plan

    cfg = PretrainConfig(
        pilot="noop", c_emp=0.001, episodes=1, max_steps=20, quiet=True,
        original=OriginalModes(rollouts="in_place_original"),
    )  # fmt: skip
    (first,) = plan([cfg], tmp_path)
    run_trainings([first], workers=1, log=lambda _: None)
    (again,) = plan([cfg], tmp_path, stems=["noop_emp_s0_in_place_original"])
    assert again.path == first.path and again.key == first.key
    assert first.path.name.startswith("noop_cemp0.001_s0_in_place_original-")
    (other,) = plan([replace(cfg, seed=1)], tmp_path, stems=["noop_emp_s1"])
    assert other.path.name.startswith("noop_emp_s1-")
