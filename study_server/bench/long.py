"""Bench section ``long``: a long study through one server process, in flat memory.

N scripted participants (100; 20 with ``--quick``; ``--extra long=N``) one after another through
one ``SessionRegistry``, as a study's server sees them: real Sessions (recorder, copilots,
fine-tunes) on the smoke protocol with the accelerated clock, each driven to DONE by a bot and
then released by the registry. Reported: the process's resident memory (after a garbage
collection, so that it is what is held, not what waits to be collected) and its OS threads at
the start, after 10 and after N participants, and the growth from the start and from the 10th
(the first participants warm caches: torch, rerun, the allocator). Floor: growth from the 10th
under 50 MB.
"""

from __future__ import annotations

import gc
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from study_server.bench import Row
from study_server.copilot.agent import Copilot
from study_server.copilot.full_pilot import make_pilot
from study_server.paths import FULL_PILOT, PROJECT, SMOKE_PROTOCOL
from study_server.server.bot import drive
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


def run_participants(tmp: Path, n: int, seed: int) -> list[tuple[int, float, int, int]]:
    """(participants done, RSS MB, OS threads, live sessions) at the start and after each."""
    protocol = load_protocol(long_protocol(tmp))
    store = ParticipantStore(tmp / "participants")
    registry = SessionRegistry(store, protocol, clock_factory=AcceleratedClock)
    pilot = "laggy" if FULL_PILOT.exists() else "sensor"
    time.sleep(1.0)  # the registry's torch warm-up thread ends
    samples = [(0, _settled_rss(), os_threads(), 0)]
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
            samples.append((i + 1, _settled_rss(), os_threads(), len(registry.live())))
    finally:
        registry.close_all()
    return samples


def _settled_rss() -> float:
    gc.collect()
    return rss_mb()


def measure(cfg) -> list[Row]:
    n = int(cfg.extra.get("long", QUICK_PARTICIPANTS if cfg.quick else PARTICIPANTS))
    if n <= WARM:
        raise SystemExit(f"error: --extra long={n}: needs more than {WARM} participants")
    with tempfile.TemporaryDirectory(prefix="bench-long-") as d:
        t0 = time.perf_counter()
        samples = run_participants(Path(d), n, cfg.seed)
        seconds = time.perf_counter() - t0
    load = os.getloadavg()
    by = {k: (rss, threads, live) for k, rss, threads, live in samples}
    start, warm, end = by[0], by[WARM], by[n]
    peak = max(rss for _, rss, _, _ in samples)
    where = (
        f"{n} participants in {seconds:.0f} s; load average {load[0]:.1f} {load[1]:.1f} on "
        f"{os.cpu_count()} cores"
    )
    rows = [
        Row("long", "RSS at start", "MB", start[0], None, "before the first participant"),
        Row("long", f"RSS after {WARM}", "MB", warm[0], None, ""),
        Row("long", f"RSS after {n}", "MB", end[0], None, f"peak {peak:.0f} MB; {where}"),
        Row("long", "RSS growth from start", "MB", end[0] - start[0], None, "caches warm up"),
        Row(
            "long",
            f"RSS growth from {WARM}",
            "MB",
            end[0] - warm[0],
            None,
            f"floor < {GROWTH_FLOOR_MB:.0f} MB",
        ),  # fmt: skip
        Row("long", "OS threads at start", "", start[1], None, ""),
        Row("long", f"OS threads after {WARM}", "", warm[1], None, ""),
        Row("long", f"OS threads after {n}", "", end[1], None, ""),
        Row("long", f"live sessions after {n}", "", end[2], None, "each released once done"),
    ]
    return rows
