"""The simulation page (``docs/results/simulation.md``) and the success table, rendered from
``simulate``'s CSV and run record alone (``simulation.py``): ``summary_table`` and
``success_markdown`` are the one rendering of the success table, on that page and in
``study-server analyze``'s report; ``best_copilots`` the paper-style best-of reading."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study_server import paper
from study_server.evaluation.simulation import (
    CONDITION_TITLES,
    CONDITIONS,
    OUTCOME_COLUMNS,
    SimulationRow,
    SimulationRun,
    mean_sd,
    mean_sd_text,
    read_rows,
    run_path,
)
from study_server.evaluation.stats import fmt
from study_server.evaluation.tables import Row, Table
from study_server.original_modes import OriginalModes


def pilot_order(pilots: Iterable[str]) -> list[str]:
    """The paper's column order (Full, Noop, Laggy, Noisy, Sensor), then any other by name."""
    order = list(paper.SIMULATION)
    return sorted(set(pilots), key=lambda p: (order.index(p) if p in order else len(order), p))


def paper_pct(pilot: str, condition: str) -> float | None:
    cell = paper.SIMULATION.get(pilot)
    if cell is None:
        return None
    return {"none": cell.alone, "noemp": cell.noemp, "emp": cell.emp}[condition]


def own_rows(rows: Sequence[SimulationRow], c_emp: float | None = None) -> list[SimulationRow]:
    """The per-pilot table's rows: each pilot with copilots trained with it, the emp copilots at
    ``c_emp`` (None: any); the rows of ``--metric paper``'s cross evaluation left out."""
    return [
        r for r in rows
        if (r.train_pilot is None or r.train_pilot == r.pilot)
        and (r.condition != "emp" or c_emp is None or r.c_emp == c_emp)
    ]  # fmt: skip


def summary_table(rows: Sequence[SimulationRow]) -> Table:
    """Success % per (pilot, condition): seeds, mean ± sd over them, the paper's number."""
    rows = own_rows(rows)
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


@dataclass(frozen=True)
class BestCopilot:
    """``--metric paper``: the copilot picked for one evaluation pilot and condition."""

    pilot: str
    condition: str
    train_pilot: str
    c_emp: float | None
    seeds: int
    success_pct_mean: float
    candidates: int
    """Copilot groups (training pilot, c_emp) it was the best of."""


def best_copilots(rows: Sequence[SimulationRow]) -> list[BestCopilot]:
    """Table 2's selection: per evaluation pilot and copilot condition, the copilots trained with
    one pilot (and, emp only, one c_emp) whose success averaged over seeds is highest (ties: the
    evaluation pilot's own copilot, then the smaller c_emp, then by name). The paper does not say
    whether it picked per seed or on the mean; this is on the mean over seeds, one choice for all
    seeds."""
    groups: dict[tuple[str, str, str, float | None], list[float]] = {}
    for r in rows:
        if r.condition == "none":
            continue
        c_emp = r.c_emp if r.condition == "emp" else None
        key = (r.pilot, r.condition, r.train_pilot or r.pilot, c_emp)
        groups.setdefault(key, []).append(r.success_pct)
    out = []
    for pilot in pilot_order(k[0] for k in groups):
        for cond in ("noemp", "emp"):
            cands = [(k, v) for k, v in groups.items() if k[:2] == (pilot, cond)]
            if not cands:
                continue

            def rank(item, own=pilot):
                (_, _, train, c), v = item
                return (-float(np.mean(v)), train != own, c or 0.0, train)

            (_, _, train, c), v = min(cands, key=rank)
            out.append(BestCopilot(pilot, cond, train, c, len(v), float(np.mean(v)), len(cands)))
    return out


def paper_metric_markdown(rows: Sequence[SimulationRow]) -> str:
    """The best-copilot table beside the per-pilot one, the selection spelled out per cell."""
    best = {(b.pilot, b.condition): b for b in best_copilots(rows)}
    alone = summary_table([r for r in rows if r.condition == "none"]).rows
    alone_cell = {
        r["pilot"]: mean_sd_text(r["success_pct_mean"], r["success_pct_sd"])
        for r in alone
        if r["condition"] == "none"
    }
    lines = [
        "| pilot | no copilot | best copilot, no emp | best copilot, emp | picked |",
        "|---|---|---|---|---|",
    ]
    for pilot in pilot_order({p for p, _ in best} | set(alone_cell)):
        cells, picked = [], []
        for cond in ("noemp", "emp"):
            b = best.get((pilot, cond))
            theirs = paper_pct(pilot, cond)
            if b is None:
                cells.append("")
                continue
            paper_text = "" if theirs is None else f" (paper {theirs})"
            cells.append(f"{b.success_pct_mean:.1f}{paper_text}")
            c = "" if b.c_emp is None else f", c_emp {b.c_emp:g}"
            picked.append(
                f"{cond}: trained with {b.train_pilot}{c} (best of {b.candidates}, {b.seeds} seeds)"
            )
        theirs = paper_pct(pilot, "none")
        own = alone_cell.get(pilot, "")
        own = own if theirs is None or not own else f"{own} (paper {theirs})"
        lines.append(f"| {pilot} | {own} | {' | '.join(cells)} | {'; '.join(picked)} |")
    return "\n".join(lines)


def landings_markdown(rows: Sequence[SimulationRow]) -> str:
    """Successes as counted beside landings, evaluation and training (rows that have them)."""
    lines = [
        "| pilot | copilot | success | landing | success, no landing | training success (last"
        " 100) | training landing (last 100) |",
        "|---|---|---|---|---|---|---|",
    ]
    for pilot in pilot_order(r.pilot for r in rows):
        for cond in CONDITIONS:
            sel = [r for r in rows if r.pilot == pilot and r.condition == cond]
            if not sel or any(r.landing_pct is None for r in sel):
                continue

            def mean(k: str, scale: float = 1.0, sel=sel) -> str:
                v = [getattr(r, k) for r in sel if getattr(r, k) is not None]
                return f"{scale * np.mean(v):.1f}" if v else ""

            cells = (
                mean("success_pct"), mean("landing_pct"), mean("success_not_landing_pct"),
                mean("train_success_last_100", 100), mean("train_landing_last_100", 100),
            )  # fmt: skip
            lines.append(f"| {pilot} | {cond} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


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
    everything, rows = rows, own_rows(rows, run.c_emp if run.metric == "paper" else None)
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
    ]
    if any(r.landing_pct is not None for r in rows):
        blocks += [
            "Successes as the original counted them (its at-site test on the legs' contact"
            " flags) beside landings (the same rule on the contacts of the game's own physics,"
            " which an in-place bonus cannot change), % of episodes, mean over seeds; the"
            " copilots' training episodes beside (% of their last 100):",
            landings_markdown(rows),
        ]
    if run.original:
        modes = OriginalModes(**run.original).changed()
        changed = ", ".join(f"`{k} = {v}`" for k, v in modes.items())
        blocks.append(f"Original-code switches of this run (`OriginalModes`): {changed}.")
    if run.metric == "paper":
        c_emps = ", ".join(f"{c:g}" for c in run.c_emps)
        blocks += [
            "## The paper's metric: the best copilot per evaluation pilot",
            'Table 2 reports each pilot "paired with the best copilot": here, per evaluation'
            " pilot, the copilots trained with each pilot of this run and, emp only, each c_emp"
            f" of {{{c_emps}}} are evaluated with it; the group (training pilot, c_emp) with the"
            " highest success averaged over the seeds is shown, named in the last column (one"
            " pick for all seeds; the paper does not say how it chose). The table above is the"
            f" per-pilot one: each pilot with its own copilots, emp at c_emp = {run.c_emp:g}.",
            paper_metric_markdown(everything),
        ]
    blocks.append(setup_markdown(rows, run, csv_name))
    return "\n\n".join(blocks) + "\n"


def page_of(csv_path: Path) -> str:
    """``page`` of the CSV at ``csv_path`` and the run record beside it."""
    csv_path = Path(csv_path)
    return page(read_rows(csv_path), SimulationRun.read(run_path(csv_path)), csv_path.name)
