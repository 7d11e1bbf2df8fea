"""``study-server sweep``: many pretrainings in parallel, each trained once and found by its key
(``copilot/training_key.py`` says what the key holds and where a finished training lies).

An interrupted sweep goes on where it stopped: the finished trainings are found, anything else is
trained again; a training killed mid-way goes on from its last save: each worker trains with
``resume_file`` = ``training_key.resume_path`` beside the checkpoint (the whole state every
``save_every`` episodes, ``copilot.resume``; removed when the training ends).

Where trainings run: in this process (``workers=1``), in worker processes (``spawn``: torch and
``fork`` do not mix; one torch thread each, one worker per core by default), or as Ray tasks
(``--ray-address``; the optional ``study-server[cluster]`` extra, imported only then). Workers only
compute; this process writes every file (the checkpoint, then the manifest, each atomically: the
manifest marks it finished), so a Ray node needs no shared disk and every training is written the
same way. Each worker checks that it runs the code the key names (source sha256, libraries), and
one training in a worker is bit-identical to the same training in this process (the same torch
build on one thread; ``tests/test_sweep.py`` checks it).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from typing import Any

from study_server.copilot.checkpoint import (
    atomic_write_json,
    command_line,
    manifest_path,
    qnet_bytes,
)
from study_server.copilot.sweep_grid import GridError, load_grid
from study_server.copilot.train import set_threads
from study_server.copilot.training_key import (
    Training,
    TrainingResult,
    finished,
    libraries,
    plan,
    resume_path,
)
from study_server.provenance import (
    atomic_write_bytes,
    sha256_bytes,
    source_sha256,
    startup_git_version,
)

MISSING_RAY = "--ray-address needs Ray: pip install 'study-server[cluster]'"


def default_workers() -> int:
    """The cores this process may run on (one training process per core)."""
    count = getattr(os, "process_cpu_count", None)  # Python 3.13+
    if count is not None:
        return count() or 1
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def train_one(t: Training, quiet: bool = False) -> TrainingResult:
    """Train ``t`` here (in a worker or this process) and return its files' content."""
    set_threads()
    want = t.inputs["code"]
    have = {"source_sha256": source_sha256(), "libraries": libraries()}
    for what, value in have.items():
        if value != want[what]:
            raise RuntimeError(
                f"this worker's code is not the code the sweep was keyed for ({what}: "
                f"{value} here, {want[what]} in the key); run the same commit everywhere"
            )
    cfg = replace(t.config, quiet=True) if quiet else t.config
    if cfg.resume_file is None:  # a worker killed mid-training goes on from its last save
        cfg = replace(cfg, resume_file=str(resume_path(t.path)))
    copilot, manifest = cfg.train(write=False)
    data = qnet_bytes(copilot.learner.q)
    if sha256_bytes(data) != manifest["checkpoint_sha256"]:
        raise RuntimeError(f"{t.name}: checkpoint bytes differ from the trained weights' hash")
    return TrainingResult(t.key, data, manifest)


def write(t: Training, result: TrainingResult) -> dict:
    """Write ``result`` at ``t.path``: the checkpoint, then the manifest (which marks it done).

    The manifest is ``pretrain``'s, with this process's command line and code version (the
    worker's code is checked to be the same) and the cache key and inputs.
    """
    manifest = {
        **result.manifest,
        "command": command_line(),
        "code_version": startup_git_version(),
        "cache_key": t.key,
        "cache_inputs": t.inputs,
    }
    atomic_write_bytes(t.path, result.checkpoint)
    atomic_write_json(manifest_path(t.path), manifest)
    return manifest


# Imported once by the forkserver: the training code, and what torch imports lazily at the first
# optimizer step (torch._dynamo: about 800 modules, a second of CPU that every worker would pay).
PRELOAD = (__name__, "torch._dynamo")


def _pool(workers: int) -> ProcessPoolExecutor:
    """Worker processes forked from a fresh server process that has imported the training code
    and run no torch op (``forkserver``), so workers and a second pool in the same run start at
    once; where there is no forkserver (Windows), fresh interpreters (``spawn``)."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(list(PRELOAD))
    else:
        context = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=set_threads)


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the workers now (not after their current task)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()


def parallel_map(fn: Callable[[Any], Any], items: Sequence[Any], workers: int | None) -> list:
    """``[fn(x) for x in items]`` in worker processes (in order); here when one worker does."""
    if workers is not None and workers < 1:
        raise SystemExit(f"--workers must be at least 1, got {workers}")
    workers = min(workers or default_workers(), len(items))
    if workers <= 1:
        return [fn(x) for x in items]
    pool = _pool(workers)
    try:
        return list(pool.map(fn, items))
    except BaseException:
        _stop(pool)
        raise
    finally:
        pool.shutdown()


def _results_local(todo: list[Training], workers: int):
    """(training, result or exception) as each training ends, in processes or here."""
    if workers <= 1:
        for t in todo:
            try:
                yield t, train_one(t)
            except Exception as e:  # noqa: BLE001 - reported per training, the others go on
                yield t, e
        return
    pool = _pool(workers)
    try:
        futures = {pool.submit(train_one, t, True): t for t in todo}
        for future in as_completed(futures):
            try:
                yield futures[future], future.result()
            except Exception as e:  # noqa: BLE001 - a worker that died fails its trainings
                yield futures[future], e
    except BaseException:
        _stop(pool)
        raise
    finally:
        pool.shutdown()


def _results_ray(todo: list[Training], address: str, workers: int | None):
    """(training, result or exception) as each Ray task ends."""
    try:
        import ray
    except ImportError:
        raise SystemExit(MISSING_RAY) from None
    started = not ray.is_initialized()
    if started:
        local = {"num_cpus": workers or default_workers(), "include_dashboard": False}
        ray.init(address=address, log_to_driver=False, **(local if address == "local" else {}))
    task = ray.remote(num_cpus=1, max_retries=0)(train_one)
    pending = {task.remote(t, True): t for t in todo}
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            t = pending.pop(ref)
            try:
                yield t, ray.get(ref)
            except Exception as e:  # noqa: BLE001 - reported per training, the others go on
                yield t, e
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()


def run_trainings(
    trainings: Sequence[Training],
    workers: int | None = None,
    ray_address: str | None = None,
    retrain: bool = False,
    log: Callable[[str], None] = print,
) -> dict[str, dict]:
    """Train what is not finished (all with ``retrain``); returns every manifest by key.

    Failed trainings are reported one line each (the traceback on stderr), the others go on;
    then SystemExit names how many failed (the finished ones are cached: run again to retry).
    """
    if workers is not None and workers < 1:
        raise SystemExit(f"--workers must be at least 1, got {workers}")
    unique = list({t.key: t for t in trainings}.values())
    manifests: dict[str, dict] = {}
    todo = []
    for t in unique:
        found = None if retrain else finished(t)
        if found is None:
            todo.append(t)
        else:
            manifests[t.key] = found
    n = min(workers or default_workers(), max(len(todo), 1))
    where = f"Ray at {ray_address}" if ray_address else f"{n} worker process(es)"
    if len(todo) == 1 and not ray_address:
        n, where = 1, "this process"
    log(
        f"{len(unique)} trainings: {len(manifests)} finished before, {len(todo)} to train"
        + (f" on {where}" if todo else "")
    )
    t0 = time.time()
    results = _results_ray(todo, ray_address, workers) if ray_address else _results_local(todo, n)
    failed: list[str] = []
    try:
        _interrupt_on_sigterm()  # `kill PID` ends the workers too, as Ctrl-C does
        for done, (t, result) in enumerate(results, 1):
            if isinstance(result, BaseException):
                failed.append(f"{t.name}: {_one_line(result)}")
                log(f"[{done}/{len(todo)}] FAILED {failed[-1]}")
                traceback.print_exception(result, file=sys.stderr)
                continue
            manifests[t.key] = m = write(t, result)
            log(
                f"[{done}/{len(todo)}] {t.name}: {m['episodes_done']} episodes, "
                f"{m['env_steps']} steps in {m['wall_seconds']:.0f} s, success "
                f"{m['success_rate']:.2f}, sha256 {m['checkpoint_sha256'][:12]}"
            )
    except KeyboardInterrupt:
        raise SystemExit(
            f"interrupted after {len(manifests)} of {len(unique)} trainings; "
            "the same command goes on with the others"
        ) from None
    finally:
        results.close()  # ends the workers if we leave early
        _interrupt_on_sigterm(restore=True)
    if todo:
        log(f"trained {len(todo) - len(failed)} in {time.time() - t0:.0f} s")
    if failed:
        raise SystemExit(
            f"{len(failed)} of {len(unique)} trainings failed (the others are written; the same "
            "command retries the failed ones): " + "; ".join(failed)
        )
    return manifests


_SIGTERM_BEFORE: list = []


def _interrupt_on_sigterm(restore: bool = False) -> None:
    """While trainings run, SIGTERM raises KeyboardInterrupt (so the workers are ended, not left
    to finish their trainings for nobody); ``restore`` puts the previous handler back."""
    if threading.current_thread() is not threading.main_thread():
        return
    if restore:
        if _SIGTERM_BEFORE:
            signal.signal(signal.SIGTERM, _SIGTERM_BEFORE.pop())
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    _SIGTERM_BEFORE.append(signal.signal(signal.SIGTERM, interrupt))


def _flat(config: dict) -> dict:
    """A config with its nested tables (``original``) as dotted keys, as a grid file names them."""
    out = {}
    for k, v in config.items():
        if isinstance(v, dict):
            out.update({f"{k}.{sub}": x for sub, x in v.items()})
        else:
            out[k] = v
    return out


def _one_line(e: BaseException) -> str:
    """``Type: message`` of a training's exception (a Ray task's: of its cause), one line."""
    cause = getattr(e, "cause", None) or e
    lines = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {lines[-1] if lines else ''}"


@dataclass
class SweepConfig:
    """Train a grid of copilots (one TOML file) in parallel; a finished training is never redone."""

    grid: str
    """The grid file: [base] settings and [grid] lists of pretrain flags (see analysis/sweeps/)."""
    out: str = "runs/sweep"
    """Folder of the checkpoints and manifests: <pilot>_cemp<c>_s<seed>-<key>.pt/.json."""
    workers: int | None = None
    """Training processes (default: one per core; 1 = in this process)."""
    dry_run: bool = False
    """List the trainings and which are finished, train nothing."""
    ray_address: str | None = None
    """Run each training as a task on this Ray cluster ("auto", "host:port", "ray://...", or
    "local" to start one here with --workers CPUs); needs the study-server[cluster] extra and
    this code (same commit) on every node."""
    retrain: bool = False
    """Train again even the trainings that are finished (they come out bit-identical on the same
    kind of CPU)."""

    def trainings(self) -> list[Training]:
        try:
            configs = load_grid(self.grid)
        except GridError as e:
            raise SystemExit(str(e)) from None
        return plan(configs, self.out)

    def run(self) -> None:
        trainings = self.trainings()
        if self.dry_run:
            unique = list({t.key: t for t in trainings}.values())
            configs = [_flat(asdict(t.config)) for t in unique]
            varying = [k for k in configs[0] if k != "out" and len({c[k] for c in configs}) > 1]
            done = 0
            for t, config in zip(unique, configs, strict=True):
                state = "finished" if finished(t) is not None else "to train"
                done += state == "finished"
                values = " ".join(f"{k}={config[k]:g}" if isinstance(config[k], float) else
                                  f"{k}={config[k]}" for k in varying)  # fmt: skip
                print(f"{state:>9}  {t.path}  {values}")
            # Grid points that differ only in settings the training does not read are one.
            same = f" ({len(trainings)} grid points)" if len(trainings) > len(unique) else ""
            print(f"{len(unique)} trainings in {self.grid}{same}: {done} finished, "
                  f"{len(unique) - done} to train")  # fmt: skip
            return
        run_trainings(trainings, self.workers, self.ray_address, self.retrain)
