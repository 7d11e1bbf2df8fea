"""The simulation table (paper Table 2): ``study-server simulate``'s CSV, its run record, its page.

``simulate`` writes one CSV row per (pilot, condition, seed) (``SimulationRow``) and a run record
beside it (``SimulationRun``: the command, its settings, code version, wall time); the page is
``page(rows, run, ...)`` of those two files alone, so it can be re-rendered from what is
committed. ``summary_table`` and ``success_markdown`` are the one rendering of the success table,
on that page and in ``study-server analyze``'s report. No torch here: the analysis imports it.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from study_server import paper
from study_server.analysis.stats import fmt
from study_server.analysis.tables import Row, Table

# The copilot conditions of a row: the pilot alone, a copilot trained without the bonus, with it.
CONDITIONS = ("none", "noemp", "emp")
CONDITION_TITLES = {"none": "no copilot", "noemp": "copilot, no emp", "emp": "copilot, emp"}
# How an episode can end (the outcome columns of the CSV, in %).
OUTCOME_COLUMNS = (
    "success_pct",
    "crash_pct",
    "off_screen_pct",
    "timeout_pct",
    "asleep_off_pad_pct",
)


@dataclass(frozen=True, kw_only=True)
class SimulationRow:
    """One row of ``simulate``'s CSV: a pilot with a copilot condition and a seed, evaluated frozen.

    The fields are the CSV's columns, in order. The training fields are those of the copilot's
    manifest (empty for the pilot alone); CSVs written by hand or by older code may lack any
    column but those in ``REQUIRED``.
    """

    pilot: str
    condition: str
    seed: int
    alpha: float | None = None
    """The copilot's tolerance alpha (empty for the pilot alone)."""
    episodes: int
    """Evaluation episodes."""
    success_pct: float
    crash_pct: float | None = None
    off_screen_pct: float | None = None
    timeout_pct: float | None = None
    asleep_off_pad_pct: float | None = None
    mean_steps: float | None = None
    override_rate: float | None = None
    """Share of steps whose executed action was not the pilot's."""
    train_episodes: int | None = None
    train_steps: int | None = None
    train_success_last_100: float | None = None
    c_emp: float | None = None
    estimator: str | None = None
    selection: str | None = None
    """How the copilot's weights were picked (the manifest's selection method)."""
    selected_episodes_trained: int | None = None
    checkpoint: str | None = None
    checkpoint_sha256: str | None = None


COLUMNS = tuple(f.name for f in fields(SimulationRow))
REQUIRED = ("pilot", "condition", "seed", "episodes", "success_pct")
# Each column's type, read off the annotation ("int | None" -> int).
_TYPES = {
    f.name: {"int": int, "float": float, "str": str}[f.type.split()[0]]
    for f in fields(SimulationRow)
}


def _parse(column: str, text: str) -> int | float | str | None:
    return None if text == "" else _TYPES[column](text)


def csv_bytes(rows: Iterable[SimulationRow]) -> bytes:
    """The CSV ``read_rows`` reads back into equal rows (empty cells for None)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS)
    writer.writeheader()
    writer.writerows(asdict(r) for r in rows)
    return buf.getvalue().encode()


def read_rows(path: Path) -> list[SimulationRow]:
    """A ``simulate`` CSV's rows; a one-line SystemExit for a file that is not one."""
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        missing = [c for c in REQUIRED if c not in (reader.fieldnames or ())]
        if missing:
            raise SystemExit(f"{path}: not a `study-server simulate` CSV (no column {missing[0]})")
        out = []
        for line, r in enumerate(reader, start=2):
            cells = {}
            for c in COLUMNS:
                if (text := r.get(c)) is None:  # column absent, or the line is short
                    continue
                try:
                    cells[c] = _parse(c, text)
                except ValueError:
                    raise SystemExit(f"{path}, line {line}: {c} {text!r} is not a number") from None
            empty = [c for c in REQUIRED if cells.get(c) is None]
            if empty:
                raise SystemExit(f"{path}, line {line}: no {empty[0]}")
            out.append(SimulationRow(**cells))
    return out


@dataclass(frozen=True)
class SimulationRun:
    """What a ``simulate`` run's CSV does not hold: its command, settings and provenance."""

    command: str
    """The command line, as typed (``study-server simulate ...``)."""
    commit: str | None
    """The code's git commit at the command's start (None outside a git checkout)."""
    dirty: bool | None
    """Whether the work tree had uncommitted changes then."""
    wall_minutes: float
    """The command's wall time, to 0.1 min."""
    full_pilot: str
    """The full pilot's checkpoint path."""
    full_pilot_sha256: str | None
    seeds: tuple[int, ...]
    """--seeds as given (each row's seed adds --seed to one of them)."""
    seed_offset: int
    """--seed."""
    eval_episodes: int
    max_steps: int
    c_emp: float
    """The emp copilots' c_emp."""
    estimator: str
    """The emp copilots' empowerment estimator."""

    def json_bytes(self) -> bytes:
        return (json.dumps(asdict(self), indent=2) + "\n").encode()

    @classmethod
    def read(cls, path: Path) -> SimulationRun:
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
            return cls(**{**data, "seeds": tuple(data["seeds"])})
        except (OSError, ValueError, TypeError, KeyError) as e:
            raise SystemExit(f"{path}: not a `study-server simulate` run record ({e})") from None


def run_path(csv_path: Path) -> Path:
    """Where the run record of ``csv_path`` lives: beside it, ``<name>.run.json``."""
    return Path(csv_path).with_suffix(".run.json")


# ------------------------------------------------------------------ the success table


def mean_sd(values: Sequence[float]) -> tuple[str, str]:
    """(mean, sd over seeds) to one decimal, "n/a" where undefined: every simulation table's."""
    v = np.asarray(values, dtype=float)
    return fmt(v.mean() if v.size else None, 1), fmt(v.std(ddof=1) if v.size > 1 else None, 1)


def mean_sd_text(mean: str, sd: str) -> str:
    if mean == "n/a":
        return "—"
    return mean if sd == "n/a" else f"{mean} ± {sd}"


def pilot_order(pilots: Iterable[str]) -> list[str]:
    """The paper's column order (Full, Noop, Laggy, Noisy, Sensor), then any other by name."""
    order = list(paper.SIMULATION)
    return sorted(set(pilots), key=lambda p: (order.index(p) if p in order else len(order), p))


def paper_pct(pilot: str, condition: str) -> float | None:
    cell = paper.SIMULATION.get(pilot)
    if cell is None:
        return None
    return {"none": cell.alone, "noemp": cell.noemp, "emp": cell.emp}[condition]


def summary_table(rows: Sequence[SimulationRow]) -> Table:
    """Success % per (pilot, condition): seeds, mean ± sd over them, the paper's number."""
    cells: dict[tuple[str, str], list[float]] = {}
    for r in rows:
        cells.setdefault((r.pilot, r.condition), []).append(r.success_pct)
    out: list[Row] = []
    for pilot in pilot_order(p for p, _ in cells):
        for cond in CONDITIONS:
            vals = cells.get((pilot, cond), [])
            theirs = paper_pct(pilot, cond)
            if not vals and theirs is None:
                continue
            mean, sd = mean_sd(vals)
            out.append(
                {
                    "pilot": pilot,
                    "condition": cond,
                    "seeds": str(len(vals)),
                    "success_pct_mean": mean,
                    "success_pct_sd": sd,
                    "paper_pct": fmt(theirs, 1),
                }
            )
    cols = ("pilot", "condition", "seeds", "success_pct_mean", "success_pct_sd", "paper_pct")
    return Table("simulation", cols, out)


def success_markdown(summary: Table) -> str:
    """The success table: a row per pilot, a column per condition, ours (the paper's)."""
    cells = {(r["pilot"], r["condition"]): r for r in summary.rows}
    lines = [
        "| pilot | " + " | ".join(CONDITION_TITLES[c] for c in CONDITIONS) + " |",
        "|---|" + "---|" * len(CONDITIONS),
    ]
    for pilot in dict.fromkeys(r["pilot"] for r in summary.rows):

        def cell(r: Row | None) -> str:
            if r is None:
                return ""
            ours = mean_sd_text(r["success_pct_mean"], r["success_pct_sd"])
            return ours if r["paper_pct"] == "n/a" else f"{ours} (paper {r['paper_pct']})"

        row = [cell(cells.get((pilot, c))) for c in CONDITIONS]
        lines.append(f"| {pilot} | " + " | ".join(row) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------ simulate's page


def outcomes_markdown(rows: Sequence[SimulationRow]) -> str:
    """How the episodes ended per (pilot, condition), means over seeds, and the override rate."""
    head = (
        "| pilot | copilot | success | crash | off screen | timeout | asleep off pad | overrides |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for pilot in pilot_order(r.pilot for r in rows):
        for cond in CONDITIONS:
            sel = [r for r in rows if r.pilot == pilot and r.condition == cond]
            if not sel:
                continue
            ends = [f"{np.mean([getattr(r, k) for r in sel]):.1f}" for k in OUTCOME_COLUMNS]
            overrides = f"{np.mean([r.override_rate for r in sel]):.2f}"
            lines.append(f"| {pilot} | {cond} | {' | '.join(ends)} | {overrides} |")
    return "\n".join(lines)


def _span(values: Iterable[int]) -> str:
    values = list(values)
    lo, hi = min(values), max(values)
    return f"{lo}" if lo == hi else f"{lo}-{hi}"


def setup_markdown(rows: Sequence[SimulationRow], run: SimulationRun, csv_name: str) -> str:
    full = summary_table([r for r in rows if r.pilot == "full"]).rows
    full_cell = mean_sd_text(full[0]["success_pct_mean"], full[0]["success_pct_sd"])
    trained = [r for r in rows if r.condition != "none"]
    pilots = pilot_order(r.pilot for r in trained)
    selections = sorted({r.selection for r in trained if r.selection})
    picked = sorted({r.selected_episodes_trained for r in trained} - {None})
    budget = "; ".join(
        f"{p} {_span(r.train_episodes for r in trained if r.pilot == p)} episodes"
        f" ({_span(r.train_steps for r in trained if r.pilot == p)} env steps)"
        for p in pilots
    )
    alphas = ", ".join(
        f"{p} " + "/".join(str(a) for a in sorted({r.alpha for r in trained if r.pilot == p}))
        for p in pilots
    )
    setup = paper.SIMULATION_SETUP
    lines = [
        "## Setup",
        f"- Full pilot: `{run.full_pilot}` (sha256 `{run.full_pilot_sha256}`), success alone"
        f" {full_cell} % (the paper's: {paper.SIMULATION['full'].alone} %). Every simulated pilot"
        " degrades it, so its skill scales every row.",
        f"- Copilots: each trained from scratch with the pilot it is evaluated with: {budget}"
        f" (the paper: {setup.train_episodes} episodes); emp copilot c_emp = {run.c_emp},"
        f" estimator `{run.estimator}`; alpha per pilot: {alphas}. Evaluation is frozen (no"
        " learning, no bonus) on seeds disjoint from training.",
        f"- Copilot weights: {'; '.join(selections)}"
        + (f" (selected after {', '.join(map(str, picked))} episodes)" if picked else "")
        + ".",
        f"- Episodes up to {run.max_steps} steps.",
        f"- Code: {run.commit} (dirty: {run.dirty}). Wall time {run.wall_minutes:.1f} min for this"
        " command (reused copilots were trained before it).",
        f"- Command: `{run.command}`",
        f"- Per-cell numbers (outcome breakdown, override rate, training stats, checkpoint"
        f" hashes): `{csv_name}`; the run's settings and provenance:"
        f" `{run_path(Path(csv_name)).name}`.",
    ]
    return "\n".join(lines)


def page(rows: Sequence[SimulationRow], run: SimulationRun, csv_name: str) -> str:
    """The Markdown page of one ``simulate`` run, from its CSV rows and run record alone."""
    setup = paper.SIMULATION_SETUP
    blocks = [
        "# Simulation: simulated pilots with and without a copilot (Lunar Lander, paper Table 2)",
        "Success rate (% of episodes landing on the pad), frozen evaluation of"
        f" {run.eval_episodes} episodes per cell, mean ± sd over seeds {list(run.seeds)}"
        f" (offset {run.seed_offset}); the paper's number in brackets (its Table 2:"
        f" {setup.eval_episodes} episodes, mean of {setup.seeds} seeds).",
        success_markdown(summary_table(rows)),
        "How the episodes ended (% of episodes, mean over seeds) and how often the executed"
        " action was not the pilot's:",
        outcomes_markdown(rows),
        setup_markdown(rows, run, csv_name),
    ]
    return "\n\n".join(blocks) + "\n"


def page_of(csv_path: Path) -> str:
    """``page`` of the CSV at ``csv_path`` and the run record beside it."""
    csv_path = Path(csv_path)
    return page(read_rows(csv_path), SimulationRun.read(run_path(csv_path)), csv_path.name)
