"""`study-server bench`: every speed figure the project promises, measured side by side in one run.

Each section module (one per name in ``SECTIONS``) has ``measure(cfg) -> list[Row]``; this module
times nothing itself, it only runs the sections and prints one table.
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass, field

import numpy as np

SECTIONS = ("sim", "dqn", "server", "browser", "sweep", "monitor", "abuse", "long", "load", "hosts")


@dataclass
class Row:
    """One benchmark figure: a name, its samples' median and p99, and a free-form note."""

    section: str
    name: str
    unit: str
    median: float
    p99: float | None = None
    note: str = ""


def summarize(section: str, name: str, samples_s: list[float] | np.ndarray, note: str = "") -> Row:
    """A Row in milliseconds from per-call durations in seconds."""
    ms = np.asarray(samples_s, dtype=np.float64) * 1e3
    return Row(section, name, "ms", float(np.median(ms)), float(np.percentile(ms, 99)), note)


def time_calls(fn, n: int, warmup: int = 10) -> np.ndarray:
    """Durations in seconds of ``n`` calls of ``fn()`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out


def format_table(rows: list[Row]) -> str:
    lines = ["| section | figure | median | p99 | unit | note |", "|---|---|---|---|---|---|"]
    for r in rows:
        p99 = "" if r.p99 is None else f"{r.p99:.3f}"
        lines.append(f"| {r.section} | {r.name} | {r.median:.3f} | {p99} | {r.unit} | {r.note} |")
    return "\n".join(lines)


@dataclass
class BenchConfig:
    """Measure speed: env step, empowerment bonus, copilot, DQN update, game loop, latency."""

    sections: tuple[str, ...] = SECTIONS
    """Which sections to run (sim, dqn, server, browser, sweep, monitor, abuse, long, load,
    hosts)."""
    quick: bool = False
    """Fewer repetitions (for smoke tests); the figures are noisier."""
    seed: int = 0
    """Seed of every random state the benchmark uses."""
    out: str | None = None
    """Also write the table (Markdown) to this path."""
    extra: dict[str, str] = field(default_factory=dict)
    """Section-specific options as key value pairs, e.g. --extra browser 0 (skip the real-browser
    latency), --extra long 200 (200 participants in the long-study section) or --extra load_n
    1,4,8 load_seconds 30 load_workers 2 (bench/load.py) or --extra hosts_n 4 hosts_seconds 30
    (bench/hosts.py)."""

    def run(self) -> None:
        rows: list[Row] = []
        for name in self.sections:
            if name not in SECTIONS:
                raise SystemExit(f"unknown bench section {name!r}; choose from {SECTIONS}")
            module = importlib.import_module(f"study_server.bench.{name}")
            section_rows = module.measure(self)
            rows.extend(section_rows)
            print(format_table(section_rows), flush=True)
        table = format_table(rows)
        print("\n" + table)
        if self.out:
            with open(self.out, "w") as f:
                f.write(table + "\n")
