"""``study-server simulate``: the paper's simulation table (Table 2, section 4.2; Reddy et al.'s).

For each simulated pilot and seed: the pilot alone, the pilot with a copilot trained without the
empowerment bonus (c_emp = 0) and with it, each evaluated frozen (no learning, no bonus, no
exploration) for ``--eval-episodes`` episodes on evaluation seeds disjoint from training. Copilots
are trained with ``PretrainConfig`` (the ``pretrain`` command's code path) through the sweep
runner (``copilot.sweep``): in parallel worker processes, each cached in ``--checkpoint-dir`` under
its configuration's key, so a copilot already trained with the same settings and code (by this
command, another simulate sharing its no-emp twins, or ``study-server sweep``) is reused, and an
interrupted run goes on where it stopped. The evaluations run in parallel too, one cell (pilot,
condition, seed) per task; the results are the same as one after another (one torch thread per
process). Writes the data (a CSV row per pilot, condition and seed; a run record beside it) and
the page ``study_server.evaluation.simulation`` renders from those two files: the table beside the
paper's numbers, how episodes ended, and the full pilot's own success (its skill sets every
number in the table).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from study_server.copilot.agent import Copilot
from study_server.copilot.checkpoint import command_line
from study_server.copilot.full_pilot import make_pilot
from study_server.copilot.sweep import parallel_map, run_trainings
from study_server.copilot.sweep_grid import per_seed
from study_server.copilot.train import (
    DEFAULT_ALPHA,
    PretrainConfig,
    evaluate_with_copilot,
    set_threads,
)
from study_server.copilot.training_key import plan
from study_server.evaluation import simulation, simulation_page
from study_server.evaluation.simulation import CONDITIONS, SimulationRow, SimulationRun
from study_server.original_modes import OriginalModes
from study_server.paths import FULL_PILOT, RESULTS, shown
from study_server.provenance import atomic_write_bytes, sha256_file, startup_git_version

# The table's conditions with a copilot: trained without the bonus, with it.
COPILOT_CONDITIONS = tuple(c for c in CONDITIONS if c != "none")


def copilot_stem(pilot: str, condition: str, seed: int, tag: str = "") -> str:
    """The name of a simulate copilot's checkpoint, before its cache key (``tag``: its
    ``OriginalModes.tag``, "" when clean)."""
    return f"{pilot}_{condition}_s{seed}" + (f"_{tag}" if tag else "")


@dataclass(frozen=True)
class Cell:
    """One cell of the table to evaluate: a pilot, a copilot condition, a seed."""

    pilot: str
    condition: str
    seed: int
    checkpoint: str | None
    """The copilot's checkpoint (None: the pilot alone)."""
    full_pilot: str
    eval_episodes: int
    max_steps: int
    original: OriginalModes = field(default_factory=OriginalModes)
    train_pilot: str | None = None
    """The copilot's training pilot when not ``pilot`` (``--metric paper``)."""
    c_emp: float | None = None
    """The emp copilot's c_emp (``--metric paper``'s sweep)."""


def evaluate_cell(cell: Cell) -> list[dict]:
    """The frozen evaluation episodes of ``cell`` (in a worker process or this one)."""
    set_threads()
    pilot = make_pilot(cell.pilot, cell.full_pilot, cell.seed, cell.original.full_pilot_epsilon)
    alpha = 1.0 if cell.pilot == "full" else DEFAULT_ALPHA[cell.pilot]
    copilot = None if cell.checkpoint is None else Copilot.load(cell.checkpoint, seed=cell.seed)
    return evaluate_with_copilot(
        pilot, copilot, alpha, cell.eval_episodes, cell.seed, cell.max_steps,
        original=cell.original,
    )  # fmt: skip


@dataclass
class SimulateConfig:
    """Cross-evaluate simulated pilots x {no copilot, copilot without emp, copilot with emp}."""

    pilots: tuple[str, ...] = ("laggy", "noisy")
    """Simulated pilots (laggy, noisy, noop, sensor)."""
    seeds: tuple[int, ...] = (0,)
    """Training/evaluation seeds (the paper averages 10)."""
    seed: int = 0
    """Offset added to every seed in --seeds (so --seed alone picks a different run)."""
    train_episodes: int = 500
    """Training episodes per copilot (the paper: 500)."""
    train_steps: int | None = None
    """Optional cap on each copilot's training env steps (stops after that episode)."""
    train_eval_every: int = 0
    """Select each copilot by a frozen evaluation every this many training episodes (pretrain's
    --eval-every; 0 = keep the last weights)."""
    train_eval_episodes: int = 50
    """Episodes per selection evaluation (pretrain's --eval-episodes; seeds disjoint from the
    table's)."""
    eval_episodes: int = 100
    """Frozen evaluation episodes per (pilot, condition, seed)."""
    c_emp: float = 0.001
    """Empowerment coefficient of the emp copilot."""
    estimator: str = "pooled"
    """Empowerment estimator of the emp copilot (pooled or trace)."""
    full_pilot: str = str(FULL_PILOT)
    """Full-pilot checkpoint; ``{seed}`` in it is each seed (one full pilot per seed, as the
    original trained: ``full_pilot_s{seed}.pt``)."""
    max_steps: int = 1000
    """Episode step limit."""
    checkpoint_dir: str = "runs/simulate"
    """The trained copilots' cache: <pilot>_<noemp|emp>_s<seed>-<key>.pt (see copilot.sweep)."""
    reuse: bool = True
    """Reuse a copilot already trained with the same configuration and code (--no-reuse trains
    every copilot again)."""
    workers: int | None = None
    """Processes for the trainings and the evaluations (default: one per core; 1 = this one)."""
    out: str = str(RESULTS / "simulation.md")
    """Markdown page; the CSV and the run record go beside it (same name, .csv and .run.json)."""
    quiet: bool = False
    """No progress bars."""
    original: OriginalModes = field(default_factory=OriginalModes)
    """The original code's behaviours, in the copilots' training and in every evaluation
    (issue 14's ablation; default: none). The no-emp copilots do not depend on the rollouts."""
    metric: Literal["per-pilot", "paper"] = "per-pilot"
    """per-pilot: each pilot with the copilots trained with it. paper: also a reading of Table
    2's selection beside it, every pilot evaluated with every pilot's copilots and, emp only,
    over --c-emps, the best per evaluation pilot on the mean over seeds (the selection named in
    the output). Not the paper's: only --pilots train copilots (the original: noop, laggy,
    noisy, sensor), emp picks among more candidates than no emp, no per-seed reading, one full
    pilot for both columns (docs/paper.md, item 10)."""
    c_emps: tuple[float, ...] = ()
    """--metric paper: the emp copilots' c_emp sweep (default: --c-emp alone; --c-emp is always
    in it and is the per-pilot table's)."""

    def sweep_c_emps(self) -> tuple[float, ...]:
        if self.metric != "paper":
            return (self.c_emp,)
        return tuple(dict.fromkeys((self.c_emp, *self.c_emps)))

    def run(self) -> None:
        set_threads()
        t0 = time.time()
        seeds = [s0 + self.seed for s0 in self.seeds]
        c_emps = self.sweep_c_emps()
        kinds = [("noemp", 0.0)] + [("emp", c) for c in c_emps]
        wanted = [(p, k, c, s) for s in seeds for p in self.pilots for k, c in kinds]
        copilots = self._train(wanted)
        cross = self.metric == "paper"
        cells = []
        for s in seeds:
            cells.append(self._cell("full", "none", s, None))
            for pilot in self.pilots:
                cells.append(self._cell(pilot, "none", s, None))
                for train_pilot in self.pilots if cross else [pilot]:
                    for k, c in kinds:
                        path = copilots[train_pilot, k, c, s][0]
                        cells.append(self._cell(pilot, k, s, path, train_pilot, c))
        rows: list[SimulationRow] = []
        for cell, rec in zip(cells, parallel_map(evaluate_cell, cells, self.workers), strict=True):
            train = None
            if cell.condition != "none":
                key = (cell.train_pilot or cell.pilot, cell.condition, cell.c_emp, cell.seed)
                train = self._train_info(*copilots[key])
                if cell.train_pilot not in (None, cell.pilot):
                    train["train_pilot"] = cell.train_pilot
            rows.append(self._row(cell.pilot, cell.condition, cell.seed, rec, train))
            self._log(rows[-1])
        if "{seed}" in self.full_pilot:  # one full pilot per seed
            shas = [(s, sha256_file(per_seed(self.full_pilot, s))) for s in seeds]
            full_sha = "; ".join(f"s{s}: {sha}" for s, sha in shas)
        else:
            full_sha = sha256_file(self.full_pilot) if seeds else None
        self._write(rows, full_sha or None, time.time() - t0)

    def _cell(
        self, pilot: str, condition: str, seed: int, path: Path | None,
        train_pilot: str | None = None, c_emp: float | None = None,
    ) -> Cell:  # fmt: skip
        return Cell(
            pilot, condition, seed, None if path is None else str(path),
            per_seed(self.full_pilot, seed),
            self.eval_episodes, self.max_steps, self.original,
            None if train_pilot == pilot else train_pilot, c_emp,
        )  # fmt: skip

    def train_configs(self, wanted: list[tuple[str, str, float, int]]) -> list[PretrainConfig]:
        """The pretrainings of (pilot, condition, c_emp, seed) as this table trains them."""
        return [
            PretrainConfig(
                pilot=pilot, c_emp=c_emp, episodes=self.train_episodes, steps=self.train_steps,
                seed=seed, estimator=self.estimator, full_pilot=per_seed(self.full_pilot, seed),
                max_steps=self.max_steps, eval_every=self.train_eval_every,
                eval_episodes=self.train_eval_episodes, quiet=self.quiet, original=self.original,
            )
            for pilot, condition, c_emp, seed in wanted
        ]  # fmt: skip

    def _train(self, wanted: list[tuple[str, str, float, int]]) -> dict[tuple, tuple[Path, dict]]:
        """Every copilot of the table, trained in parallel unless already cached: by (pilot,
        condition, c_emp, seed), its checkpoint path and manifest."""
        configs = self.train_configs(wanted)
        # The emp copilots of a c_emp sweep are told apart by their c_emp; --c-emp's keep the
        # plain name (and so the cache of per-pilot runs).
        stems = [
            copilot_stem(
                p if k == "noemp" or c == self.c_emp else f"{p}_cemp{c:g}",
                k,
                s,
                self.original.tag(with_rollouts=k == "emp"),
            )
            for p, k, c, s in wanted
        ]
        trainings = plan(configs, self.checkpoint_dir, stems)
        manifests = run_trainings(trainings, self.workers, retrain=not self.reuse)
        return {w: (t.path, manifests[t.key]) for w, t in zip(wanted, trainings, strict=True)}

    @staticmethod
    def _train_info(path: Path, manifest: dict) -> dict:
        selection = manifest.get("selection", {})
        recent = manifest.get("episodes", [])[-100:]
        landed = [e["landed"] for e in recent if "landed" in e]
        original = OriginalModes(**manifest["config"].get("original", {}))
        return {
            "train_landing_last_100": sum(landed) / len(landed) if landed else None,
            "original": original.label(),
            "train_episodes": manifest["episodes_done"],
            "train_steps": manifest["env_steps"],
            "train_success_last_100": manifest["success_rate_last_100"],
            "c_emp": manifest["config"]["c_emp"],
            "estimator": manifest["config"]["estimator"],
            "selection": selection.get("method", "last weights"),
            "selected_episodes_trained": selection.get("selected_episodes_trained"),
            "checkpoint": str(path),
            "checkpoint_sha256": manifest["checkpoint_sha256"],
        }

    def _row(
        self, pilot: str, condition: str, seed: int, episodes: list[dict], train
    ) -> SimulationRow:
        outcomes = [e["outcome"] for e in episodes]
        landed = [e["landed"] for e in episodes]
        no_landing = [o == "success" and not a for o, a in zip(outcomes, landed, strict=True)]

        def pct(outcome: str) -> float:
            return 100.0 * outcomes.count(outcome) / len(outcomes)

        if train is None:
            train = {"original": self.original.label()}

        return SimulationRow(
            pilot=pilot,
            condition=condition,
            seed=seed,
            alpha=DEFAULT_ALPHA[pilot] if condition != "none" else None,
            episodes=len(episodes),
            success_pct=pct("success"),
            crash_pct=pct("crash"),
            off_screen_pct=pct("off_screen"),
            timeout_pct=pct("timeout"),
            asleep_off_pad_pct=pct("asleep_off_pad"),
            mean_steps=float(np.mean([e["steps"] for e in episodes])),
            override_rate=float(np.mean([e["override_rate"] for e in episodes])),
            landing_pct=100.0 * sum(landed) / len(landed),
            success_not_landing_pct=100.0 * sum(no_landing) / len(no_landing),
            **train,
        )

    def _log(self, row: SimulationRow) -> None:
        print(
            f"{row.pilot:>6} {row.condition:>5} seed {row.seed}"
            + (f" (copilot of {row.train_pilot})" if row.train_pilot else "")
            + (f" c_emp {row.c_emp:g}" if row.condition == "emp" else "")
            + f": success {row.success_pct:.1f}% (landing {row.landing_pct:.1f}%, "
            f"crash {row.crash_pct:.0f}%, "
            f"timeout {row.timeout_pct:.0f}%, overrides {row.override_rate:.2f})",
            flush=True,
        )

    def _write(self, rows: list[SimulationRow], full_sha: str | None, seconds: float) -> None:
        """The CSV and the run record, then the page rendered from those files alone."""
        out = Path(self.out)
        csv_path = out.with_suffix(".csv")
        version = startup_git_version()
        run = SimulationRun(
            command=" ".join(["study-server", *command_line()[1:]]),
            commit=version["commit"],
            dirty=version["dirty"],
            wall_minutes=round(seconds / 60, 1),
            full_pilot=str(shown(self.full_pilot)),  # the page names no machine's folders
            full_pilot_sha256=full_sha,
            seeds=tuple(self.seeds),
            seed_offset=self.seed,
            eval_episodes=self.eval_episodes,
            max_steps=self.max_steps,
            c_emp=self.c_emp,
            estimator=self.estimator,
            metric=self.metric,
            c_emps=self.sweep_c_emps() if self.metric == "paper" else (),
            original=None if self.original.is_clean else asdict(self.original),
        )
        atomic_write_bytes(csv_path, simulation.csv_bytes(rows))
        atomic_write_bytes(simulation.run_path(csv_path), run.json_bytes())
        text = simulation_page.page_of(csv_path)
        atomic_write_bytes(out, text.encode())
        print(text)
