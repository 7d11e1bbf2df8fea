"""Bench section ``server``: the game loop in real time with 1 and 4 sessions, and fine-tuning.

- ``game loop rate`` / ``step interval``: N scripted participants (bots driving real Sessions
  with the real clock, recorder, copilot and empowerment bonus) play at the same time in this
  process; the rate is steps per second of play (breaks excluded) and the interval is the time
  between consecutive step starts. Both conditions run with the bonus on (settled between episodes)
  and fine-tune between episodes, so the others' fine-tunes compete with each loop as they
  would in a study. Floors: mean >= 49.5 Hz, p99 interval <= 25 ms with 4 sessions.
- ``step compute``: the work of one step (keys, copilot, env, the state for the bonus, record,
  frame), without sleep; the bonuses are computed after the episode (``game_loop``).
- ``fine-tune, 500-step episode``: what a participant waits for after a full-length episode:
  500 updates on a 500-transition buffer plus the atomic checkpoint save. Floor: <= 2 s.
- ``recording a whole session``: the CPU seconds of recording one participant's whole plan on
  the default protocol through a ``Recorder``, ``session.rrd`` rebuilt at each block's end (as
  the session does) beside rebuilt after every episode (as it once did).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from study_server.bench import Row, summarize
from study_server.copilot.agent import Copilot
from study_server.copilot.full_pilot import make_pilot
from study_server.copilot.observation import COPILOT_OBS_DIM
from study_server.experimenter.bot import drive
from study_server.paths import PROJECT, STUDY_PROTOCOL
from study_server.server.game_loop import MAX_LAG_S, PilotKeys, RealClock
from study_server.server.protocol import load_protocol
from study_server.server.registry import SessionRegistry
from study_server.server.storage import ParticipantStore

REPO = PROJECT
FULL_PILOT = REPO / "checkpoints" / "full_pilot.pt"
SESSIONS = (1, 4)


def bench_protocol(tmp: Path) -> Path:
    """smoke.toml turned into long blocks of full-length episodes, bonus on in both conditions.

    Uses the trained copilots when they exist, else fresh ones (the timing is the same)."""
    text = (REPO / "protocols" / "smoke.toml").read_text()
    for i, cond in enumerate(("emp", "noemp")):
        ckpt = REPO / "checkpoints" / f"copilot_laggy_{cond}.pt"
        if not ckpt.exists():
            ckpt = tmp / f"copilot_{cond}.pt"
            Copilot(seed=i).save(ckpt)
        text = text.replace(f'"checkpoints/copilot_laggy_{cond}.pt"', f'"{ckpt}"')
    text = text.replace('"web_assets/', f'"{REPO}/web_assets/')
    text = text.replace('name = "smoke"', 'name = "bench"')
    text = re.sub(r"\[practice\][^\n]*\nepisodes = \d+\nmax_steps = \d+",
                  "[practice]\nepisodes = 1\nmax_steps = 1", text)  # fmt: skip
    text = re.sub(r"\[condition_block\][^\n]*\nepisodes = \d+\nmax_steps = \d+",
                  "[condition_block]\nepisodes = 1000\nmax_steps = 500", text)  # fmt: skip
    text = text.replace("c_emp = 0.0\n", "c_emp = 0.001\n")
    text = text.replace("finetune_budget_s = 0.2", "finetune_budget_s = 2.0")
    text = text.replace("pause_s = 0.1", "pause_s = 0.5")
    path = tmp / "protocols" / "bench.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def run_sessions(
    tmp: Path,
    n: int,
    seconds: float,
    seed: int,
    on_start: Callable[[SessionRegistry], None] | None = None,
) -> tuple[list, float]:
    """``n`` bots playing at once in real time for ``seconds`` once all of them fly with a
    copilot (``on_start(registry)`` then); returns every episode's result and the clock time the
    measurement started."""
    protocol = load_protocol(bench_protocol(tmp))
    store = ParticipantStore(tmp / f"participants_{n}")
    registry = SessionRegistry(store, protocol, clock_factory=RealClock)
    pilot = "full" if FULL_PILOT.exists() else "sensor"  # the full pilot flies long episodes
    stop = threading.Event()
    sessions, threads = [], []
    for i in range(n):
        _, token = store.create(protocol)
        s = registry.get(token, keys=PilotKeys(make_pilot(pilot, FULL_PILOT, seed + i)))
        sessions.append(s)
        rng = np.random.default_rng(seed + i)
        t = threading.Thread(target=drive, args=(s, rng, 3600.0, stop), daemon=True)
        threads.append(t)
    for t in threads:
        t.start()
    # Loading copilots (and torch's first optimizer) takes seconds: measure only once every
    # session is playing its copilot block.
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        views = [s.view() for s in sessions]
        if all(v.block_index is not None and v.block_index >= 1 for v in views):
            break
        time.sleep(0.05)
    if on_start is not None:  # before the measurement: what it starts runs through all of it
        on_start(registry)
    t_start = RealClock().now()
    time.sleep(seconds)
    stop.set()
    registry.close_all()  # stops the loops mid-episode (recorded as aborted)
    for t in threads:
        t.join(5)
    return [r for s in sessions for r in s.loop_stats], t_start


# A 50 Hz deadline loop doing nothing, in its own process: what the host's load alone does to
# timing, to read the session figures against (other processes may share the cores).
_EMPTY_LOOP = """
import json, sys, time
n = int(sys.argv[1]); t0 = time.perf_counter(); ts = []
for k in range(n):
    d = t0 + k / 50 - time.perf_counter()
    if d > 0:
        time.sleep(d)
    ts.append(time.perf_counter())
print(json.dumps(ts))
"""


def start_empty_loop(seconds: float) -> subprocess.Popen:
    cmd = [sys.executable, "-c", _EMPTY_LOOP, str(int(seconds * 50))]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)


def empty_loop_intervals(proc: subprocess.Popen) -> np.ndarray:
    out, _ = proc.communicate(timeout=120)
    return np.diff(np.asarray(json.loads(out)))


def finetune_seconds(repeats: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.empty(repeats)
    with tempfile.TemporaryDirectory(prefix="bench-ft-") as d:
        for i in range(repeats):
            copilot = Copilot(seed=seed + i)
            for _ in range(500):
                o, o2 = rng.normal(size=(2, COPILOT_OBS_DIM)).astype(np.float32)
                copilot.add_transition(o, int(rng.integers(6)), float(rng.normal()), o2, False)
            t0 = time.perf_counter()
            stats = copilot.finetune(n_updates=500, time_budget_s=60.0)
            copilot.save(Path(d) / "ft.pt")
            copilot.save_learner(Path(d) / "ft.learner.pt")  # what the session writes too
            out[i] = time.perf_counter() - t0
            assert stats["updates"] == 500
    return out


def measure(cfg) -> list[Row]:
    torch.set_num_threads(1)  # as the server runs (SessionRegistry sets it)
    seconds = 6.0 if cfg.quick else 20.0
    rows: list[Row] = []
    reference: list[subprocess.Popen] = []
    rows += _sessions_rows(seconds, cfg.seed, reference)
    load = os.getloadavg()[0]
    ref = empty_loop_intervals(reference[0])
    rows.append(summarize("server", "step interval, empty loop in another process", ref,
                          f"machine jitter alone; load average {load:.1f} on "
                          f"{os.cpu_count()} cores"))  # fmt: skip
    ft = finetune_seconds(1 if cfg.quick else 3, cfg.seed)
    note = "500 updates + checkpoint and learner-state save; floor <= 2 s"
    rows.append(Row("server", "fine-tune, 500-step episode", "s", float(np.median(ft)),
                    float(ft.max()), note))  # fmt: skip
    per_block, n = session_rrd_cpu(False, cfg.quick, cfg.seed)
    per_episode, _ = session_rrd_cpu(True, cfg.quick, cfg.seed)
    rows.append(Row("server", "recording a whole session, session.rrd per block", "s", per_block,
                    None, f"CPU over {n} episodes of the default protocol, episode files "
                    "included; as the session does it"))  # fmt: skip
    rows.append(Row("server", "recording a whole session, session.rrd per episode", "s",
                    per_episode, None, f"same episodes; {per_episode / per_block:.1f}x: each "
                    "rebuild re-reads every episode so far"))  # fmt: skip
    return rows


def _sessions_rows(seconds: float, seed: int, reference: list) -> list[Row]:
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench-server-") as d:
        for n in SESSIONS:
            # The empty reference loop runs during the 4-session measurement.
            on_start = (lambda _: reference.append(start_empty_loop(seconds))) if n == 4 else None
            results, t_start = run_sessions(Path(d), n, seconds, seed, on_start)
            intervals, costs = [], []
            for r in results:
                keep = r.step_times >= t_start
                intervals.append(np.diff(r.step_times[keep]))
                costs.append(r.step_cost_s[keep[: len(r.step_cost_s)]])
            intervals, costs = np.concatenate(intervals), np.concatenate(costs)
            late = int((intervals > 0.04).sum())
            who = f"{n} session{'s' if n > 1 else ''}"
            hz = len(intervals) / float(intervals.sum())
            floor = "; floor >= 49.5" if n == 4 else ""
            stalls = sum(r.reanchors for r in results)
            rows.append(Row("server", f"game loop rate, {who}", "Hz", hz, None,
                            f"mean over {len(intervals)} intervals, {stalls} stalls > "
                            f"{MAX_LAG_S * 1e3:.0f} ms re-anchored{floor}"))  # fmt: skip
            floor = "; floor p99 <= 25 ms" if n == 4 else ""
            rows.append(summarize("server", f"step interval, {who}", intervals,
                                  f"{late} intervals > 40 ms{floor}"))  # fmt: skip
            rows.append(summarize("server", f"step compute, {who}", costs,
                                  "keys+copilot+env+snapshot+record+frame"))  # fmt: skip
    return rows


def session_rrd_cpu(every_episode: bool, quick: bool, seed: int) -> tuple[float, int]:
    """(CPU seconds, episodes): one participant's whole plan on the default protocol recorded
    through a Recorder (500 random-valued steps per full-length episode, the env's real scene),
    ``session.rrd`` rebuilt after every episode or, as the session does, at each block's end."""
    from study_server.lander.env import PAD_Y, AveLunarLander
    from study_server.server.game_loop import read_pose
    from study_server.server.plan import episode_plan
    from study_server.server.recorder import Recorder, StepRecord

    protocol = load_protocol(STUDY_PROTOCOL, check_files=False)
    rng = np.random.default_rng(seed)
    env = AveLunarLander()
    with tempfile.TemporaryDirectory(prefix="bench-rrd-") as d:
        store = ParticipantStore(Path(d))
        record, _ = store.create(protocol)
        plan = episode_plan(protocol, record)
        if quick:
            plan = tuple(s for s in plan if s.episode > s.episodes - 5)  # each block's last 5
        recorder = Recorder(store.dir(record.id), record, protocol)
        cpu0 = time.process_time()
        for slot in plan:
            key = slot.key(1)
            env.reset(seed=int(rng.integers(2**31)))
            world = {"terrain": [list(map(float, p)) for p in env.terrain],
                     "flag_x": [env.helipad_x1, env.helipad_x2], "pad_y": PAD_Y,
                     "pad_chunk": env.pad_chunk, "start_pose": list(read_pose(env))}  # fmt: skip
            recorder.event("episode_start", episode_key=key)
            obs = rng.normal(size=(slot.max_steps, 9)).astype(np.float32)
            for k in range(slot.max_steps):
                recorder.log_step(key, StepRecord(
                    step=k, frame_seq=k, client_ms=20.0 * k, obs=obs[k], keys=1,
                    human_action=int(rng.integers(6)), copilot_action=int(rng.integers(6)),
                    executed_action=int(rng.integers(6)), reward=float(rng.normal()),
                    emp_bonus=float(rng.uniform()), copilot_reward=float(rng.normal()),
                    server_t=0.02 * k, pose=tuple(rng.uniform(-1, 15, size=9).tolist()),
                ))  # fmt: skip
            recorder.end_episode(key, {"steps": slot.max_steps}, {"obs": obs}, world)
            if every_episode or slot.ends_block:
                recorder.rebuild_session_soon()
                recorder.flush()  # the rebuild, done now rather than in the break
        recorder.close()
        return time.process_time() - cpu0, len(plan)
