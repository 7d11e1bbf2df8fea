"""``study-server simulate``: the paper's simulation table (Table 2, section 4.2; Reddy et al.'s).

For each simulated pilot and seed: the pilot alone, the pilot with a copilot trained without the
empowerment bonus (c_emp = 0) and with it, each evaluated frozen (no learning, no bonus, no
exploration) for ``--eval-episodes`` episodes on evaluation seeds disjoint from training. Copilots
are trained with ``PretrainConfig`` (the ``pretrain`` command's code path) or, with ``--reuse``
(default on), loaded from ``--checkpoint-dir`` when a checkpoint of that name already exists, so
``pretrain`` runs launched in parallel can feed one table. Writes the data (a CSV row per pilot,
condition and seed; a run record beside it) and the page ``study_server.analysis.simulation``
renders from those two files: the table beside the paper's numbers, how episodes ended, and the
full pilot's own success (its skill sets every number in the table).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study_server.analysis import simulation
from study_server.analysis.simulation import SimulationRow, SimulationRun
from study_server.copilot.agent import Copilot
from study_server.copilot.checkpoint import command_line
from study_server.copilot.full_pilot import make_pilot
from study_server.copilot.train import (
    DEFAULT_ALPHA,
    PretrainConfig,
    evaluate_with_copilot,
    set_threads,
)
from study_server.provenance import atomic_write_bytes, startup_git_version


def copilot_path(checkpoint_dir: str, pilot: str, condition: str, seed: int) -> Path:
    return Path(checkpoint_dir) / f"{pilot}_{condition}_s{seed}.pt"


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
    full_pilot: str = "checkpoints/full_pilot.pt"
    """Full-pilot checkpoint."""
    max_steps: int = 1000
    """Episode step limit."""
    checkpoint_dir: str = "runs/simulate"
    """Where trained copilots go (and are reused from): <pilot>_<noemp|emp>_s<seed>.pt."""
    reuse: bool = True
    """Load a copilot from --checkpoint-dir instead of training it when the file exists."""
    out: str = "docs/results/simulation.md"
    """Markdown page; the CSV and the run record go beside it (same name, .csv and .run.json)."""
    quiet: bool = False
    """No progress bars."""

    def run(self) -> None:
        set_threads()
        t0 = time.time()
        rows: list[SimulationRow] = []
        full_sha = None
        for s0 in self.seeds:
            s = s0 + self.seed
            full = make_pilot("full", self.full_pilot, s)
            full_sha = full.sha256
            rec = evaluate_with_copilot(full, None, 1.0, self.eval_episodes, s, self.max_steps)
            rows.append(self._row("full", "none", s, rec, None))
            self._log(rows[-1])
            for pilot_name in self.pilots:
                alpha = DEFAULT_ALPHA[pilot_name]
                pilot = make_pilot(pilot_name, self.full_pilot, s)
                rec = evaluate_with_copilot(
                    pilot, None, alpha, self.eval_episodes, s, self.max_steps
                )
                rows.append(self._row(pilot_name, "none", s, rec, None))
                self._log(rows[-1])
                for condition in ("noemp", "emp"):
                    copilot, train_info = self._copilot(pilot_name, condition, s)
                    rec = evaluate_with_copilot(
                        pilot, copilot, alpha, self.eval_episodes, s, self.max_steps
                    )
                    rows.append(self._row(pilot_name, condition, s, rec, train_info))
                    self._log(rows[-1])
        self._write(rows, full_sha, time.time() - t0)

    def _copilot(self, pilot: str, condition: str, seed: int) -> tuple[Copilot, dict]:
        path = copilot_path(self.checkpoint_dir, pilot, condition, seed)
        c_emp = self.c_emp if condition == "emp" else 0.0
        if self.reuse and path.exists():
            copilot = Copilot.load(path, seed=seed)
            manifest = json.loads(path.with_suffix(".json").read_text())
            self._check_reused(path, manifest, pilot, c_emp, seed)
        else:
            cfg = PretrainConfig(
                pilot=pilot, c_emp=c_emp,
                episodes=self.train_episodes, steps=self.train_steps, seed=seed, out=str(path),
                estimator=self.estimator, full_pilot=self.full_pilot, max_steps=self.max_steps,
                eval_every=self.train_eval_every, eval_episodes=self.train_eval_episodes,
                quiet=self.quiet,
            )  # fmt: skip
            copilot, manifest = cfg.train(write=True)
        info = {
            "train_episodes": manifest["episodes_done"],
            "train_steps": manifest["env_steps"],
            "train_success_last_100": manifest["success_rate_last_100"],
            "c_emp": manifest["config"]["c_emp"],
            "estimator": manifest["config"]["estimator"],
            "selection": manifest.get("selection", {}).get("method", "last weights"),
            "selected_episodes_trained": manifest.get("selection", {}).get(
                "selected_episodes_trained"
            ),
            "checkpoint": str(path),
            "checkpoint_sha256": copilot.sha256,
        }
        return copilot, info

    def _check_reused(self, path: Path, manifest: dict, pilot: str, c_emp: float, seed: int):
        """A reused copilot must have been trained as this command would train it."""
        config = manifest["config"]
        want = {
            "pilot": pilot, "c_emp": c_emp, "seed": seed, "max_steps": self.max_steps,
            "full_pilot": self.full_pilot,
        }  # fmt: skip
        if c_emp > 0:
            want["estimator"] = self.estimator
        wrong = {k: (config.get(k), v) for k, v in want.items() if config.get(k) != v}
        if wrong:
            detail = ", ".join(f"{k} is {have!r}, not {v!r}" for k, (have, v) in wrong.items())
            raise SystemExit(
                f"{path}: trained differently from what this command asks ({detail}); "
                "pass another --checkpoint-dir or --no-reuse"
            )

    def _row(
        self, pilot: str, condition: str, seed: int, episodes: list[dict], train
    ) -> SimulationRow:
        outcomes = [e["outcome"] for e in episodes]

        def pct(outcome: str) -> float:
            return 100.0 * outcomes.count(outcome) / len(outcomes)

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
            **(train or {}),
        )

    def _log(self, row: SimulationRow) -> None:
        print(
            f"{row.pilot:>6} {row.condition:>5} seed {row.seed}: "
            f"success {row.success_pct:.1f}% (crash {row.crash_pct:.0f}%, "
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
            full_pilot=self.full_pilot,
            full_pilot_sha256=full_sha,
            seeds=tuple(self.seeds),
            seed_offset=self.seed,
            eval_episodes=self.eval_episodes,
            max_steps=self.max_steps,
            c_emp=self.c_emp,
            estimator=self.estimator,
        )
        atomic_write_bytes(csv_path, simulation.csv_bytes(rows))
        atomic_write_bytes(simulation.run_path(csv_path), run.json_bytes())
        text = simulation.page_of(csv_path)
        atomic_write_bytes(out, text.encode())
        print(text)
