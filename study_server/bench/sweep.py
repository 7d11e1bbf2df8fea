"""Bench section ``sweep``: a sweep's wall time against the same trainings one after another.

Four small pretrainings (Laggy pilot on the shipped full pilot, c_emp 0 and 0.001, seeds 0 and 1;
``--quick`` makes them shorter) are trained from scratch twice, each time into an empty cache
folder: one after another in this process (what four ``pretrain`` commands in a row do), then as
one sweep on worker processes (one per core, at least 2), the workers' start-up included. Then the
same sweep once more, where every training is found in the cache. The notes give the speed-up,
whether the two ways made bit-identical checkpoints, and how busy the machine was (other
processes share the cores: the serial row's CPU seconds against its wall time say how much of a
core it had).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from study_server.bench import Row
from study_server.copilot.sweep import default_workers, run_trainings
from study_server.copilot.train import PretrainConfig
from study_server.copilot.training_key import plan
from study_server.evaluation.synthetic import full_pilot_checkpoint

SECTION = "sweep"


def _configs(full_pilot: Path, quick: bool) -> list[PretrainConfig]:
    budget = {"episodes": 3, "max_steps": 200} if quick else {"episodes": 15, "max_steps": 400}
    return [
        PretrainConfig(
            pilot="laggy", c_emp=c_emp, seed=seed, full_pilot=str(full_pilot),
            learning_starts=100, quiet=True, **budget,
        )
        for seed in (0, 1)
        for c_emp in (0.0, 0.001)
    ]  # fmt: skip


def _timed(configs: list[PretrainConfig], out: Path, workers: int) -> tuple[float, float, dict]:
    """Wall and this process's CPU seconds of the whole sweep (keys, cache look-up, workers,
    trainings, writes), and the checkpoints' sha256 by key."""
    t0, cpu0 = time.perf_counter(), time.process_time()
    trainings = plan(configs, out)
    manifests = run_trainings(trainings, workers=workers, log=lambda _: None)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    return seconds, cpu, {t.key: manifests[t.key]["checkpoint_sha256"] for t in trainings}


def measure(cfg) -> list[Row]:
    workers = min(4, max(2, default_workers()))
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        root = Path(tmp)
        configs = _configs(full_pilot_checkpoint(root), cfg.quick)
        serial, serial_cpu, serial_sha = _timed(configs, root / "serial", workers=1)
        parallel, _, parallel_sha = _timed(configs, root / "parallel", workers=workers)
        cached, _, _ = _timed(configs, root / "parallel", workers=workers)
    n = len(configs)
    same = "yes" if serial_sha == parallel_sha else "NO"
    load = f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    return [
        Row(SECTION, f"{n} pretrainings one after another", "s", serial, None,
            f"in this process, {serial_cpu:.1f} s of CPU (the rest: other processes); {load}"),
        Row(SECTION, f"the same {n} as one sweep, {workers} workers", "s", parallel, None,
            f"speed-up x{serial / parallel:.2f} over one after another, worker start-up included; "
            f"bit-identical checkpoints: {same}"),
        Row(SECTION, "the same sweep again (all cached)", "s", cached, None,
            "finds every training by its key, trains nothing"),
    ]  # fmt: skip
