"""Bench section ``long``: a long study through one server process, in flat memory.

N scripted participants (100; 20 with ``--quick``; ``--extra long=N``) one after another through
one ``SessionRegistry``, as a study's server sees them: real Sessions (recorder, copilots,
fine-tunes) on the smoke protocol with the accelerated clock, each driven to DONE by a bot and
then released by the registry. Reported: the process's resident memory (after a garbage
collection and glibc's ``malloc_trim``, so that it is what is held, not garbage waiting to be
collected nor freed heap the allocator keeps: without them a sample lands anywhere in a band
about 100 MB wide; the untrimmed figures are in the notes) and its OS threads at the start,
after 1, 10 and N participants, and the growth from the start and from the 10th
(the first participants warm caches: torch, rerun, the allocator). Floor: growth from the 10th
under 50 MB.
"""

from __future__ import annotations

import ctypes
import gc
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from study_server.bench import Row
from study_server.copilot.agent import Copilot
from study_server.copilot.full_pilot import make_pilot
from study_server.experimenter.bot import drive
from study_server.paths import FULL_PILOT, PROJECT, SMOKE_PROTOCOL
from study_server.server.game_loop import AcceleratedClock, PilotKeys
from study_server.server.protocol import load_protocol
from study_server.server.registry import SessionRegistry
from study_server.server.storage import ParticipantStore

PARTICIPANTS, QUICK_PARTICIPANTS, WARM = 100, 20, 10
GROWTH_FLOOR_MB = 50.0


def rss_mb() -> float:
    """This process's resident memory (Linux: /proc/self/status VmRSS), MB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def os_threads() -> int:
    return len(os.listdir("/proc/self/task"))


def long_protocol(tmp: Path) -> Path:
    """protocols/smoke.toml with absolute paths; the trained copilots, else fresh ones."""
    text = SMOKE_PROTOCOL.read_text()
    for i, cond in enumerate(("emp", "noemp")):
        ckpt = PROJECT / "checkpoints" / f"copilot_laggy_{cond}.pt"
        if not ckpt.exists():
            ckpt = tmp / f"copilot_{cond}.pt"
            Copilot(seed=i).save(ckpt)
        text = text.replace(f'"checkpoints/copilot_laggy_{cond}.pt"', f'"{ckpt}"')
    text = text.replace('"web_assets/', f'"{PROJECT}/web_assets/')
    path = tmp / "protocols" / "long.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def run_participants(tmp: Path, n: int, seed: int) -> dict[int, tuple[float, float, int, int]]:
    """Participants done -> (RSS MB trimmed, untrimmed, OS threads, live sessions), from 0."""
    protocol = load_protocol(long_protocol(tmp))
    store = ParticipantStore(tmp / "participants")
    registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
    pilot = "laggy" if FULL_PILOT.exists() else "sensor"
    time.sleep(1.0)  # the registry's torch warm-up thread ends
    samples = {0: (*_settled_rss(), os_threads(), 0)}
    try:
        for i in range(n):
            _, token = store.create(protocol)
            session = registry.get(token, keys=PilotKeys(make_pilot(pilot, FULL_PILOT, seed + i)))
            assert session is not None
            drive(session, np.random.default_rng(seed + i), timeout_s=300.0)
            del session
            deadline = time.monotonic() + 60.0
            while registry.live() and time.monotonic() < deadline:  # released once idle
                time.sleep(0.05)
            samples[i + 1] = (*_settled_rss(), os_threads(), len(registry.live()))
    finally:
        registry.close_all()
    return samples


def _settled_rss() -> tuple[float, float]:
    """(RSS after gc and malloc_trim, RSS after gc only), MB."""
    gc.collect()
    untrimmed = rss_mb()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)  # glibc: give freed heap pages back
    except (OSError, AttributeError):  # another libc: the untrimmed figure stands
        pass
    return rss_mb(), untrimmed


def measure(cfg) -> list[Row]:
    n = int(cfg.extra.get("long", QUICK_PARTICIPANTS if cfg.quick else PARTICIPANTS))
    if n <= WARM:
        raise SystemExit(f"error: --extra long={n}: needs more than {WARM} participants")
    with tempfile.TemporaryDirectory(prefix="bench-long-") as d:
        t0 = time.perf_counter()
        samples = run_participants(Path(d), n, cfg.seed)
        seconds = time.perf_counter() - t0
    load = os.getloadavg()
    start, first, warm, end = (samples[k] for k in (0, 1, WARM, n))
    peak = max(raw for _, raw, _, _ in samples.values())
    where = (
        f"{n} participants in {seconds:.0f} s; load average {load[0]:.1f} {load[1]:.1f} on "
        f"{os.cpu_count()} cores"
    )

    def mb(name: str, value: float, note: str) -> Row:
        return Row("long", name, "MB", value, None, note)

    def count(name: str, value: int, note: str = "") -> Row:
        return Row("long", name, "", value, None, note)

    growth = f"floor < {GROWTH_FLOOR_MB:.0f} MB; untrimmed {end[1] - warm[1]:.0f}"
    return [
        mb("RSS at start", start[0], f"before the first participant; untrimmed {start[1]:.0f}"),
        mb("RSS after 1", first[0], f"torch and rerun warmed up; untrimmed {first[1]:.0f}"),
        mb(f"RSS after {WARM}", warm[0], f"untrimmed {warm[1]:.0f}"),
        mb(f"RSS after {n}", end[0], f"untrimmed {end[1]:.0f}, peak {peak:.0f}; {where}"),
        mb("RSS growth from start", end[0] - start[0], "caches warm up"),
        mb(f"RSS growth from {WARM}", end[0] - warm[0], growth),
        count("OS threads at start", start[2]),
        count(f"OS threads after {WARM}", warm[2]),
        count(f"OS threads after {n}", end[2]),
        count(f"live sessions after {n}", end[3], "each released once done"),
    ]
