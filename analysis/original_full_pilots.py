"""The original's full pilots, one per seed (issue 14), and the pilots built on them flying alone.

    .venv/bin/python analysis/original_full_pilots.py --episodes 200 \
        --out docs/results/original-full-pilots.md runs/original_full/full_pilot_s*.pt
    .venv/bin/python analysis/original_full_pilots.py --render docs/results/original-full-pilots.csv

The original trained one full pilot per run (docs/paper.md item 8): `train-pilot --lr 1e-3 --steps
500000 --selection mean_reward --seed S` trains one as it did. Each given full pilot, and the
shipped one beside them, flies alone with the Laggy and Noisy pilots built on it, greedy and
acting epsilon-greedy 0.02 as the original's did (`OriginalModes.full_pilot_epsilon`), on
simulate's evaluation seeds (every cell the same episodes). The counts go to a CSV beside the
page; `--render CSV` makes the page again from the CSV and the full pilots' manifests (beside
their checkpoints) alone, byte for byte. The full pilots are small (160 kB): commit them with their
manifests (`docs/results/original-full-pilots/`) and give those paths.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study_server import paper
from study_server.copilot import simulate
from study_server.copilot.sweep import parallel_map
from study_server.evaluation.stats import wilson
from study_server.original_modes import OriginalModes
from study_server.paths import FULL_PILOT, shown
from study_server.provenance import atomic_write_bytes, sha256_file

REPO = Path(__file__).resolve().parent.parent
PILOTS = ("full", "laggy", "noisy")
EPSILONS = (0.0, 0.02)
MAX_STEPS = 1000  # simulate's episode limit
OUTCOMES = ("success", "crash", "off_screen", "timeout", "asleep_off_pad")
COLUMNS = ("checkpoint", "sha256", "pilot", "epsilon", "episodes", "seed", *OUTCOMES)


@dataclass(frozen=True)
class Cell:
    checkpoint: str
    pilot: str
    epsilon: float
    episodes: int
    seed: int


def run_cell(cell: Cell) -> dict[str, int]:
    """The pilot alone: simulate's evaluation of a cell without a copilot."""
    modes = OriginalModes(full_pilot_epsilon=cell.epsilon)
    alone = simulate.Cell(cell.pilot, "none", cell.seed, None, cell.checkpoint, cell.episodes,
                          MAX_STEPS, modes)  # fmt: skip
    episodes = simulate.evaluate_cell(alone)
    counts = dict.fromkeys(OUTCOMES, 0)
    for e in episodes:
        counts[e["outcome"]] += 1
    return counts


def csv_text(rows: list[dict]) -> str:
    out = io.StringIO()
    w = csv.DictWriter(out, COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return out.getvalue()


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows or set(rows[0]) != set(COLUMNS):
        raise SystemExit(f"{path}: not a CSV of this script (columns {', '.join(COLUMNS)})")
    for r in rows:
        for k in ("episodes", "seed", *OUTCOMES):
            r[k] = int(r[k])
        r["epsilon"] = float(r["epsilon"])
    return rows


def _manifest(checkpoint: str) -> dict:
    path = (REPO / checkpoint).with_suffix(".json")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"{path}: no readable manifest of {checkpoint} ({e})") from None


def _rate(r: dict) -> float:
    return 100.0 * r["success"] / r["episodes"]


def _wilson(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.1f} ({lo:.1f}-{hi:.1f})"


def page(rows: list[dict], csv_path: Path) -> str:
    """The page, from the CSV's rows (``csv_path``: where they were read) and the manifests."""
    order = list(dict.fromkeys(r["checkpoint"] for r in rows))
    cell = {(r["checkpoint"], r["pilot"], r["epsilon"]): r for r in rows}
    n, seed = rows[0]["episodes"], rows[0]["seed"]
    shipped = str(shown(FULL_PILOT))
    heads = [f"{p} {'greedy' if e == 0 else f'eps {e:g}'}" for p in PILOTS for e in EPSILONS]
    lines = [
        "# The original's full pilots, one per seed, and their pilots alone (issue 14)",
        "",
        f"Success % alone, {n} episodes per cell (Wilson 95 % interval), on simulate's "
        f"evaluation seeds (seed {seed}; every cell the same episodes). Each full pilot trained "
        "as the original's (`train-pilot --lr 1e-3 --steps 500000 --selection mean_reward "
        "--seed S`: baselines' rule keeps the best rounded mean return of 100 episodes, checked "
        "every 10,000 steps); the Laggy and Noisy pilots are built on it, greedy or acting "
        "epsilon-greedy 0.02 as the original's did (docs/paper.md item 8).",
        "",
        "| full pilot | seed | kept at step | its mean return | " + " | ".join(heads) + " |",
        "|---|---|---|---|" + "---|" * len(heads),
    ]
    trained = [c for c in order if c != shipped]
    for c in order:
        m = _manifest(c) if c != shipped else None
        if m is None:
            who, s, step, ret = "shipped (ours: lr 3e-4, greedy evaluations)", "-", "-", "-"
        else:
            sel = m["selected"]
            who, s = f"`{Path(c).name}`", str(m["config"]["seed"])
            step, ret = str(sel["step"]), str(sel.get("mean_100_return", "-"))
        vals = [
            _wilson(cell[c, p, e]["success"], cell[c, p, e]["episodes"])
            for p in PILOTS
            for e in EPSILONS
        ]
        lines.append(f"| {who} | {s} | {step} | {ret} | " + " | ".join(vals) + " |")
    if len(trained) >= 2:
        means = []
        for p in PILOTS:
            for e in EPSILONS:
                x = np.array([_rate(cell[c, p, e]) for c in trained])
                means.append(f"{x.mean():.1f} ± {x.std(ddof=1):.1f}")
        lines.append(f"| mean ± sd of the {len(trained)} seeds | | | | " + " | ".join(means) + " |")
    lines.append(
        "| paper, Table 2 alone | | | | "
        + " | ".join(f"{paper.SIMULATION[p].alone}" for p in PILOTS for _ in EPSILONS)
        + " |"
    )
    lines += ["", "## The full pilots", ""]
    for c in trained:
        m = _manifest(c)
        checks = m.get("mean_reward_checks", [])
        lines.append(
            f"- `{Path(c).name}`: sha256 `{cell[c, 'full', 0.0]['sha256'][:16]}`, "
            f"{m['train_episodes']} training episodes, {len(checks)} checks "
            f"({sum(x['kept'] for x in checks)} kept a new best), "
            f"{m['wall_seconds'] / 60:.0f} min, code {str(m['code_version']['commit'])[:12]}."
        )
    csv_rel = str(shown(csv_path))
    lines += ["", f"Made from `{csv_rel}` by `python analysis/original_full_pilots.py "
              f"--render {csv_rel}`.", ""]  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, nargs="*", help="full pilots trained per seed")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", type=Path, help="the page (the CSV goes beside it; with --render, "
                    "where the page goes, by default beside the CSV)")  # fmt: skip
    ap.add_argument("--render", type=Path, help="make the page again from this CSV alone")
    args = ap.parse_args()
    if args.render is not None:
        csv_path = args.render.resolve()
        out = args.out or csv_path.with_suffix(".md")
        atomic_write_bytes(out, page(read_csv(csv_path), csv_path).encode())
        return
    if not args.checkpoint or args.out is None:
        ap.error("give the full pilots' checkpoints and --out (or --render CSV)")
    checkpoints = [FULL_PILOT, *args.checkpoint]
    cells = [
        Cell(str(c), p, e, args.episodes, args.seed)
        for c in checkpoints
        for p in PILOTS
        for e in EPSILONS
    ]
    counts = parallel_map(run_cell, cells, args.workers)
    shas = {c: sha256_file(c) for c in checkpoints}
    rows = [
        {"checkpoint": str(shown(Path(c.checkpoint))), "sha256": shas[Path(c.checkpoint)],
         "pilot": c.pilot, "epsilon": c.epsilon, "episodes": c.episodes, "seed": c.seed, **k}
        for c, k in zip(cells, counts, strict=True)
    ]  # fmt: skip
    csv_path = args.out.resolve().with_suffix(".csv")
    atomic_write_bytes(csv_path, csv_text(rows).encode())
    text = page(read_csv(csv_path), csv_path)
    atomic_write_bytes(csv_path.with_suffix(".md"), text.encode())
    print(text)


if __name__ == "__main__":
    main()
