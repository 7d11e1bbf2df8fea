"""``study-server simulate``: the simulation table of AvE / Reddy et al. (section 7 of the spec).

For each simulated pilot and seed: the pilot alone, the pilot with a copilot trained without the
empowerment bonus (c_emp = 0) and with it, each evaluated frozen (no learning, no bonus, no
exploration) for ``--eval-episodes`` episodes on evaluation seeds disjoint from training. Copilots
are trained with ``PretrainConfig`` (the ``pretrain`` command's code path) or, with ``--reuse``
(default on), loaded from ``--checkpoint-dir`` when a checkpoint of that name already exists, so
``pretrain`` runs launched in parallel can feed one table. Writes Markdown + CSV beside the
paper's numbers and the full pilot's own success (its skill sets every number in the table).
"""

from __future__ import annotations

import csv
import io
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study_server.analysis.tables import PAPER_SIMULATION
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

CONDITIONS = ("none", "noemp", "emp")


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
    """Markdown table; the CSV goes beside it (same name, .csv)."""
    quiet: bool = False
    """No progress bars."""

    def run(self) -> None:
        set_threads()
        t0 = time.time()
        rows: list[dict] = []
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

    def _row(self, pilot: str, condition: str, seed: int, episodes: list[dict], train) -> dict:
        outcomes = [e["outcome"] for e in episodes]
        row = {
            "pilot": pilot,
            "condition": condition,
            "seed": seed,
            "alpha": DEFAULT_ALPHA[pilot] if condition != "none" else None,
            "episodes": len(episodes),
            "success_pct": 100.0 * outcomes.count("success") / len(outcomes),
            "crash_pct": 100.0 * outcomes.count("crash") / len(outcomes),
            "off_screen_pct": 100.0 * outcomes.count("off_screen") / len(outcomes),
            "timeout_pct": 100.0 * outcomes.count("timeout") / len(outcomes),
            "asleep_off_pad_pct": 100.0 * outcomes.count("asleep_off_pad") / len(outcomes),
            "mean_steps": float(np.mean([e["steps"] for e in episodes])),
            "override_rate": float(np.mean([e["override_rate"] for e in episodes])),
        }
        row.update(train or {})
        return row

    def _log(self, row: dict) -> None:
        print(
            f"{row['pilot']:>6} {row['condition']:>5} seed {row['seed']}: "
            f"success {row['success_pct']:.1f}% (crash {row['crash_pct']:.0f}%, "
            f"timeout {row['timeout_pct']:.0f}%, overrides {row['override_rate']:.2f})",
            flush=True,
        )

    def _write(self, rows: list[dict], full_sha: str | None, seconds: float) -> None:
        out = Path(self.out)
        keys: list[str] = []
        for r in rows:
            keys += [k for k in r if k not in keys]
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_bytes(out.with_suffix(".csv"), buf.getvalue().encode())

        def cell(pilot: str, condition: str) -> str:
            vals = [
                r["success_pct"]
                for r in rows
                if r["pilot"] == pilot and r["condition"] == condition
            ]
            if not vals:
                return ""
            sd = f" ± {np.std(vals, ddof=1):.1f}" if len(vals) > 1 else ""
            return f"{np.mean(vals):.1f}{sd}"

        def paper(v) -> str:
            return "" if v is None else f"{v:.1f}"

        version = startup_git_version()
        lines = [
            "# Simulation: simulated pilots with and without a copilot (Lunar Lander)",
            "",
            "Success rate (% of episodes landing on the pad), frozen evaluation of "
            f"{self.eval_episodes} episodes per cell, mean ± sd over seeds {list(self.seeds)}"
            f" (offset {self.seed}); the paper's number after each (AvE Table, 10 seeds).",
            "",
            "| pilot | no copilot | copilot, no emp | copilot, emp | paper: none / no emp / emp |",
            "|---|---|---|---|---|",
        ]
        full_cell = cell("full", "none")
        lines.append(f"| full | {full_cell} | | | {paper(PAPER_SIMULATION['full'][0])} / / |")
        for p in self.pilots:
            pn = PAPER_SIMULATION.get(p, (None, None, None))
            lines.append(
                f"| {p} | {cell(p, 'none')} | {cell(p, 'noemp')} | {cell(p, 'emp')} | "
                f"{paper(pn[0])} / {paper(pn[1])} / {paper(pn[2])} |"
            )
        lines += [
            "",
            "How the episodes ended (% of episodes, mean over seeds) and how often the executed"
            " action was not the pilot's:",
            "",
            "| pilot | copilot | success | crash | off screen | timeout | asleep off pad |"
            " overrides |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for p in ("full", *self.pilots):
            for condition in ("none", "noemp", "emp"):
                sel = [r for r in rows if r["pilot"] == p and r["condition"] == condition]
                if not sel:
                    continue
                cells = [
                    f"{np.mean([r[k] for r in sel]):.1f}"
                    for k in (
                        "success_pct", "crash_pct", "off_screen_pct", "timeout_pct",
                        "asleep_off_pad_pct",
                    )
                ]  # fmt: skip
                overrides = f"{np.mean([r['override_rate'] for r in sel]):.2f}"
                lines.append(f"| {p} | {condition} | {' | '.join(cells)} | {overrides} |")
        trained = [r for r in rows if r["condition"] != "none"]
        selections = sorted({r["selection"] for r in trained})
        picked = sorted({r["selected_episodes_trained"] for r in trained} - {None})

        def span(values) -> str:
            lo, hi = min(values), max(values)
            return f"{lo}" if lo == hi else f"{lo}-{hi}"

        budget = "; ".join(
            f"{p} {span([r['train_episodes'] for r in trained if r['pilot'] == p])} episodes"
            f" ({span([r['train_steps'] for r in trained if r['pilot'] == p])} env steps)"
            for p in self.pilots
            if any(r["pilot"] == p for r in trained)
        )
        lines += [
            "",
            "## Setup",
            f"- Full pilot: `{self.full_pilot}` (sha256 `{full_sha}`), success alone {full_cell} %"
            " (the paper's: 58.2 %). Every simulated pilot degrades it, so its skill scales every"
            " row.",
            f"- Copilots: each trained from scratch with the pilot it is evaluated with: {budget}"
            f" (the paper: 500 episodes); emp copilot c_emp = {self.c_emp}, estimator"
            f" `{self.estimator}`;"
            " alpha per pilot: "
            + ", ".join(f"{p} {DEFAULT_ALPHA[p]}" for p in self.pilots)
            + ". Evaluation is frozen (no learning, no bonus) on seeds disjoint from training.",
            f"- Copilot weights: {'; '.join(selections)}"
            + (f" (selected after {', '.join(map(str, picked))} episodes)" if picked else "")
            + ".",
            f"- Episodes up to {self.max_steps} steps.",
            f"- Code: {version['commit']} (dirty: {version['dirty']}). Wall time {seconds / 60:.1f}"
            " min for this command (reused copilots were trained before it).",
            f"- Command: `{' '.join(['study-server', *command_line()[1:]])}`",
            f"- Per-cell numbers (outcome breakdown, override rate, training stats, checkpoint"
            f" hashes): `{out.with_suffix('.csv').name}`.",
        ]
        atomic_write_bytes(out, ("\n".join(lines) + "\n").encode())
        print("\n".join(lines))
