"""Tiny-budget real training through the real code paths (CLI subprocesses and in-process)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from study_server.copilot.agent import Copilot
from study_server.copilot.checkpoint import load_qnet
from study_server.copilot.dqn import DQNConfig, DQNLearner
from study_server.copilot.train import PretrainConfig, control_spec, run_copilot_episode
from study_server.copilot.train_pilot import TrainPilotConfig
from study_server.lander.env import AveLunarLander
from study_server.lander.pilots import SensorPilot
from study_server.provenance import sha256_file

torch.set_num_threads(1)  # tiny nets: threads only add overhead, and the cores are shared
CLI = [sys.executable, "-m", "study_server.cli"]


def _cli(*args: str) -> subprocess.CompletedProcess:
    out = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-3000:]
    return out


@pytest.mark.slow
def test_train_pilot_then_pretrain_cli_smoke_with_emp(tmp_path):
    # train-pilot in process (the same config object the CLI builds), pretrain as a real CLI
    # subprocess: one process start-up (importing every command) is enough for the smoke test.
    full = tmp_path / "full.pt"
    TrainPilotConfig(
        steps=400, learning_starts=100, eval_every=200, eval_episodes=2, test_episodes=2,
        max_steps=100, seed=1, out=str(full),
    ).run()  # fmt: skip
    pilot_manifest = json.loads(full.with_suffix(".json").read_text())
    assert pilot_manifest["checkpoint_sha256"] == sha256_file(full)
    assert [e["step"] for e in pilot_manifest["evaluations"]] == [200, 400]
    assert pilot_manifest["test"]["episodes"] == 2
    assert load_qnet(full)[0].obs_dim == 9  # the full pilot sees the pad, no history

    out = tmp_path / "cop.pt"
    _cli(
        "pretrain", "--pilot", "laggy", "--c-emp", "0.001", "--estimator", "pooled",
        "--episodes", "2", "--max-steps", "80", "--learning-starts", "50", "--seed", "3",
        "--full-pilot", str(full), "--out", str(out),
    )  # fmt: skip
    m = json.loads(out.with_suffix(".json").read_text())
    assert m["checkpoint_sha256"] == sha256_file(out)
    assert m["full_pilot_sha256"] == pilot_manifest["checkpoint_sha256"]
    assert m["episodes_done"] == 2 and len(m["episodes"]) == 2 and m["complete"]
    assert m["config"]["alpha"] == 0.7 and m["config"]["c_emp"] == 0.001
    assert m["config"]["estimator"] == "pooled" and m["seed"] == 3
    assert m["updates"] > 0 and m["code_version"]["commit"]
    assert all(e["outcome"] is not None for e in m["episodes"])
    assert all(e["mean_bonus"] > 0 for e in m["episodes"])  # the bonus was really added
    assert "pretrain" in m["command"]
    cop = Copilot.load(out, seed=0)
    assert cop.sha256 == m["checkpoint_sha256"]


def test_dqn_updates_lower_td_loss_on_real_transitions():
    env = AveLunarLander()
    learner = DQNLearner(9, 6, DQNConfig(lr=1e-3), seed=0)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(600):
        a = int(rng.integers(6))
        nxt, r, term, trunc, _ = env.step(a)
        learner.buffer.add(obs, a, r, nxt, term)
        obs = nxt if not (term or trunc) else env.reset()[0]
    before = [p.detach().clone() for p in learner.q.parameters()]

    def td_loss_on_whole_buffer() -> float:
        n, b = len(learner.buffer), learner.buffer
        with torch.no_grad():
            q_sa = learner.q(b.obs[:n]).gather(1, b.actions[:n])[:, 0]
            a2 = learner.q(b.next_obs[:n]).argmax(1)
            q2 = learner.target(b.next_obs[:n]).gather(1, a2[:, None])[:, 0]
            y = b.rewards[:n] + 0.99 * (1 - b.dones[:n]) * q2
            return float(torch.nn.functional.smooth_l1_loss(q_sa, y))

    loss0 = td_loss_on_whole_buffer()
    for _ in range(400):  # the target stays fixed: fewer than 500 updates
        learner.update()
    assert td_loss_on_whole_buffer() < 0.7 * loss0
    assert all(not torch.equal(a, b) for a, b in zip(before, learner.q.parameters(), strict=True))
    learner.update()
    learner.n_updates = 499
    learner.update()  # the 500th update copies online -> target
    x = torch.randn(3, 9)
    assert torch.equal(learner.target(x), learner.q(x))


def test_copilot_pretraining_loop_learns_and_terminal_is_not_bootstrapped():
    cop = Copilot(seed=0, dqn=DQNConfig(learning_starts=50))
    w0 = cop.learner.q.trunk[0].weight.detach().clone()
    env = AveLunarLander(max_steps=120)
    recs = [
        run_copilot_episode(
            env,
            SensorPilot(),
            cop,
            control_spec(0.1),
            env_seed=i,
            pilot_seed=i,
            learn=True,
            learning_starts=50,
        )
        for i in range(2)
    ]
    n = sum(r["steps"] for r in recs)
    buf = cop.learner.buffer
    assert len(buf) == n  # one transition per step, the last ones included
    # A step's transition is stored one step late (it needs the next pilot action), so the
    # buffer first holds 50 transitions at step 51: one update per step from there on.
    assert cop.learner.n_updates == n - 50
    assert not torch.equal(w0, cop.learner.q.trunk[0].weight)
    dones = buf.dones[: len(buf)].numpy()
    ends = np.cumsum([r["steps"] for r in recs]) - 1
    # done flags only at the episode ends, and only for terminations (a timeout bootstraps)
    assert set(np.flatnonzero(dones)) <= set(ends)
    for r, end in zip(recs, ends, strict=True):
        assert dones[end] == float(r["outcome"] != "timeout")
    # each stored next_obs is the following step's obs (same episode)
    np.testing.assert_array_equal(buf.next_obs[: ends[0]].numpy(), buf.obs[1 : ends[0] + 1].numpy())


@pytest.mark.slow
def test_simulate_tiny(tmp_path, capsys):
    from study_server.copilot.simulate import SimulateConfig
    from study_server.evaluation.simulation import SimulationRun
    from study_server.evaluation.simulation_page import page_of

    full = Path(__file__).resolve().parents[1] / "checkpoints" / "full_pilot.pt"
    if not full.exists():
        pytest.skip("no shipped full pilot")
    out = tmp_path / "sim.md"
    ck = tmp_path / "ck"
    cfg = SimulateConfig(
        pilots=("sensor",), seeds=(0,), train_episodes=2, eval_episodes=2, max_steps=60,
        train_eval_every=1, train_eval_episodes=1, workers=2,
        full_pilot=str(full), checkpoint_dir=str(ck), out=str(out), quiet=True,
    )  # fmt: skip
    cfg.run()
    assert (
        "2 trainings: 0 finished before, 2 to train on 2 worker process(es)"
        in capsys.readouterr().out
    )
    text = out.read_text()
    assert "| sensor |" in text and "| full |" in text and "58.2" in text
    assert "| sensor | emp |" in text  # the outcome table
    assert "best of frozen evaluations every 1 episodes" in text
    csv = out.with_suffix(".csv").read_bytes()
    assert len(csv.splitlines()) == 1 + 4  # full alone + sensor x {none, noemp, emp}
    # The page is the renderer's of the two files written beside it, and of nothing else.
    assert text == page_of(out.with_suffix(".csv"))
    run = SimulationRun.read(out.with_suffix(".run.json"))
    assert run.seeds == (0,) and run.eval_episodes == 2 and run.max_steps == 60
    # Within the project, as the project names it: the page names no machine's folders.
    assert run.full_pilot == "checkpoints/full_pilot.pt" and len(run.full_pilot_sha256) == 64
    emp = sorted(ck.glob("sensor_emp_s0-*.pt"))
    assert len(emp) == 1
    # Again in one process: the copilots come from the cache, the evaluations run one after
    # another here, and the table is the same to the byte.
    replace(cfg, workers=1).run()
    assert "2 trainings: 2 finished before, 0 to train" in capsys.readouterr().out
    assert out.with_suffix(".csv").read_bytes() == csv
    # Another c_emp is another emp copilot, trained beside the first (never mislabelled as it);
    # the no-emp copilot is the same training and is reused. (In this process: the worker
    # processes' start-up was most of this test's time, and the first run covered them.)
    replace(cfg, c_emp=0.01, workers=1).run()
    assert "2 trainings: 1 finished before, 1 to train" in capsys.readouterr().out
    assert len(list(ck.glob("sensor_emp_s0-*.pt"))) == 2 and emp[0].exists()
    assert len(list(ck.glob("sensor_noemp_s0-*.pt"))) == 1


@pytest.mark.slow
def test_pretrain_keeps_the_best_evaluated_weights(tmp_path):
    # Frozen selection evaluations do not disturb training (their own seeds, no learning), so the
    # weights a 4-episode run selected at episode 2 are exactly those a 2-episode run ends with.
    def run(episodes: int) -> dict:
        cfg = PretrainConfig(
            pilot="laggy", c_emp=0.0, episodes=episodes, eval_every=2, eval_episodes=2,
            max_steps=80, learning_starts=40, seed=5, out=str(tmp_path / f"c{episodes}.pt"),
            quiet=True,
        )  # fmt: skip
        _, manifest = cfg.train(write=True)
        return manifest

    long, short = run(4), run(2)
    sel = long["selection"]
    assert [e["episodes_trained"] for e in sel["evaluations"]] == [2, 4]
    picked = sel["selected_episodes_trained"]
    assert sel["selected_success"] == max(e["success"] for e in sel["evaluations"])
    if picked == 2:
        assert long["checkpoint_sha256"] == short["checkpoint_sha256"]
    else:  # the later weights won: they differ from the 2-episode ones
        assert long["checkpoint_sha256"] != short["checkpoint_sha256"]


@pytest.mark.slow
@pytest.mark.parametrize(
    "original",
    [
        [],
        ["--original.rollouts", "in_place_original", "--original.no-history-reset"],
        pytest.param(
            [
                "--original.rollouts",
                "in_place_original",
                "--original.no-history-reset",
                "--original.pilot-queries-per-step",
                "2",
                "--original.history-source",
                "env_query",
                "--original.selection",
                "mean_step_reward",
                "--checkpoint-every",
                "150",
                "--original.budget",
                "env_steps",
                "--original.timeouts",
                "terminal",
            ],
            marks=pytest.mark.slow,
        ),  # fmt: skip
    ],
    ids=["clean", "in-place-keep-history", "every-original-switch"],
)
def test_a_killed_pretraining_goes_on_from_its_resume_file_bit_for_bit(tmp_path, original):
    """SIGKILL a pretraining once it has saved its state, run the same command again: it goes on
    from the save and ends with the checkpoint and episodes of the run never stopped (with the
    bonus's RNG, the Laggy pilot's memory and the copilot's history carried over)."""
    import signal
    import time

    def args(name: str) -> list[str]:
        return [
            "pretrain", "--pilot", "laggy", "--c-emp", "0.001", "--episodes", "6",
            "--save-every", "2", "--eval-every", "3", "--eval-episodes", "2",
            "--max-steps", "80", "--learning-starts", "40", "--seed", "3", "--quiet",
            "--out", str(tmp_path / f"{name}.pt"), *original,
        ]  # fmt: skip

    _cli(*args("whole"))
    state = tmp_path / "state.pt"
    resumed = [*args("resumed"), "--resume-file", str(state)]
    proc = subprocess.Popen([*CLI, *resumed], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while not state.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    assert state.exists(), "the run ended before its first save: nothing was resumed"
    second = _cli(*resumed)
    assert "going on from episode" in second.stdout
    assert not state.exists()  # removed once the training ended
    whole = json.loads((tmp_path / "whole.json").read_text())
    again = json.loads((tmp_path / "resumed.json").read_text())
    assert sha256_file(tmp_path / "resumed.pt") == sha256_file(tmp_path / "whole.pt")
    assert again["episodes"] == whole["episodes"] and again["updates"] == whole["updates"]
    assert again["selection"] == whole["selection"]


@pytest.mark.slow
def test_a_resume_file_of_other_settings_is_refused(tmp_path):
    state = tmp_path / "state.pt"
    common = ["pretrain", "--pilot", "laggy", "--c-emp", "0", "--episodes", "4", "--save-every",
              "2", "--max-steps", "60", "--learning-starts", "30", "--quiet",
              "--resume-file", str(state)]  # fmt: skip
    cfg = PretrainConfig(
        pilot="laggy", c_emp=0.0, episodes=4, save_every=2, max_steps=60, learning_starts=30,
        seed=1, quiet=True, out=str(tmp_path / "a.pt"), resume_file=str(state),
    )  # fmt: skip
    # Keep the state of episode 2: stop the run right after its save.
    import study_server.copilot.resume as resume

    saved = resume.save

    def save_then_stop(*a, **k):
        saved(*a, **k)
        raise KeyboardInterrupt

    resume.save = save_then_stop
    try:
        with pytest.raises(KeyboardInterrupt):
            cfg.train(write=False)
    finally:
        resume.save = saved
    assert state.exists()
    out = subprocess.run([*CLI, *common, "--seed", "2", "--out", str(tmp_path / "b.pt")],
                         capture_output=True, text=True, timeout=240)  # fmt: skip
    assert out.returncode == 1 and "written by a training with other settings" in out.stderr
    assert "Traceback" not in out.stderr and state.exists()
    # The same settings and code go on from it where git cannot tell the commit (a `git status`
    # timed out on a loaded machine, or a results file made the checkout dirty): the code is
    # named by its source digest.
    env = {**os.environ, "GIT_DIR": str(tmp_path / "no-git")}
    out = subprocess.run([*CLI, *common, "--seed", "1", "--out", str(tmp_path / "c.pt")],
                         capture_output=True, text=True, timeout=240, env=env)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "going on from episode 2" in out.stdout and not state.exists()


@pytest.mark.slow
def test_train_pilot_keeps_the_originals_best_mean_return(tmp_path):
    """--selection mean_reward (baselines deepq.learn's rule): its checks, recomputed here from
    the episodes the manifest records, and the kept step is the last check that beat all before
    it."""
    out = tmp_path / "full.pt"
    _cli(
        "train-pilot", "--steps", "3000", "--max-steps", "20", "--learning-starts", "100",
        "--selection", "mean_reward", "--checkpoint-every", "200", "--eval-every", "1000",
        "--eval-episodes", "2", "--test-episodes", "2", "--lr", "1e-3", "--out", str(out),
    )  # fmt: skip
    m = json.loads(out.with_suffix(".json").read_text())
    ends, checks = m["episode_ends"], m["mean_reward_checks"]
    want, best = [], None
    for t in range(0, 3000, 200):
        ended = [r for step, r in ends if step <= t]
        if t <= 100 or len(ended) < 100:  # baselines: more than 100 episodes begun
            continue
        mean = round(float(np.mean(ended[-100:])), 1)
        kept = best is None or mean > best
        best = mean if kept else best
        want.append({"step": t, "mean_100_return": mean, "kept": kept})
    assert checks == want and len(want) >= 3
    assert m["selected"]["step"] == [c["step"] for c in want if c["kept"]][-1]
    assert len(m["evaluations"]) == 3  # the greedy evaluations still run, and are recorded


def test_manifests_record_a_command_without_this_machines_paths():
    from study_server.paths import PROJECT
    from study_server.provenance import portable_command

    venv = "/home/someone/lab/.venv/bin/study-server"
    assert portable_command([venv, "pretrain", "--seed", "3"]) == [
        "study-server", "pretrain", "--seed", "3"
    ]  # fmt: skip
    # python -m study_server.cli: argv[0] is the module's file
    module = str(PROJECT / "study_server" / "cli.py")
    assert portable_command([module, "sweep"]) == ["study-server", "sweep"]
    script = str(PROJECT / "analysis" / "cemp_sweep.py")
    assert portable_command([script, "--out", "x"]) == ["analysis/cemp_sweep.py", "--out", "x"]
    assert portable_command(["/opt/elsewhere/run.py"]) == ["run.py"]


@pytest.mark.slow
def test_portable_manifests_rewrites_only_the_command(tmp_path):
    import json
    import subprocess
    import sys

    from study_server.paths import PROJECT

    src = tmp_path / "runs" / "x.json"
    src.parent.mkdir()
    manifest = {"command": ["/somewhere/study_server/cli.py", "sweep"], "seed": 3, "out": "a"}
    src.write_text(json.dumps(manifest))
    subprocess.run(
        [sys.executable, "analysis/portable_manifests.py", "--to", str(tmp_path / "d"), str(src)],
        cwd=PROJECT, check=True,
    )  # fmt: skip
    got = json.loads((tmp_path / "d" / "x.json").read_text())
    assert got == {**manifest, "command": ["study-server", "sweep"]}
