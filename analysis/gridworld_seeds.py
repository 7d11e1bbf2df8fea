"""The gridworld's Table 1 over several seeds (issue 29): each seed's `study-server gridworld`
CSV pooled, with Wilson 95 % intervals, beside the paper's numbers.

    .venv/bin/python analysis/gridworld_seeds.py --out docs/results/gridworld-seeds.md \
        docs/results/gridworld.csv docs/results/gridworld-runs/gridworld-s1.csv ... \
        --original-goal-draw docs/results/gridworld-runs/gridworld-original-goals-s0.csv

Each row pools one (scenario, assistant, goal set) over the given seeds: successes over trials
(Wilson's interval treats the trials as independent, which seeds and trials are), the per-seed
success %, mean steps over every successful trial (ours count the step onto the goal: the paper's
code counted one fewer), and whether the paper's success % lies inside the interval. The runs
with the original code's goal draw (`--original-goal-draw`) get a table of their own.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from study_server.evaluation.stats import wilson
from study_server.paths import shown
from study_server.provenance import atomic_write_bytes

KEY = ("scenario", "assistant", "goal_set")


def _read(path: Path) -> list[dict]:
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise SystemExit(f"{path}: cannot read: {e.strerror or e}") from None
    if not rows or not set(KEY) <= set(rows[0]):
        raise SystemExit(f"{path}: not a `study-server gridworld` CSV")
    return rows


def pooled(paths: list[Path]) -> tuple[list[dict], list[str]]:
    """Rows pooled over the runs (one per seed; two runs of one seed are refused), and seeds."""
    runs = [_read(p) for p in paths]
    seeds = [r[0]["seed"] for r in runs]
    if len(set(seeds)) != len(seeds):
        raise SystemExit(f"the same seed twice among {[str(p) for p in paths]}: {seeds}")
    out: dict[tuple, dict] = {}
    for rows in runs:
        for r in rows:
            cell = out.setdefault(tuple(r[k] for k in KEY), {
                **{k: r[k] for k in KEY}, "trials": 0, "successes": 0, "steps": 0.0,
                "per_seed": [], "paper_success_pct": r["paper_success_pct"],
                "paper_mean_steps": r["paper_mean_steps"],
            })  # fmt: skip
            k, n = int(r["successes"]), int(r["trials"])
            cell["trials"] += n
            cell["successes"] += k
            if k:
                cell["steps"] += k * float(r["mean_steps"])
            cell["per_seed"].append(f"{100 * k / n:.0f}")
    if any(len(c["per_seed"]) != len(runs) for c in out.values()):
        raise SystemExit("the runs do not have the same rows (scenarios, assistants)")
    return list(out.values()), seeds


def table(rows: list[dict], scenario: str) -> str:
    lines = [
        "| assistant | goal set | success % (95 % interval) | per seed | mean steps "
        "| paper success % | paper inside | paper mean steps |",
        "|---|---|---|---|---:|---:|---|---:|",
    ]
    for c in rows:
        if c["scenario"] != scenario:
            continue
        k, n = c["successes"], c["trials"]
        low, high = wilson(k, n)
        paper = c["paper_success_pct"]
        # On the interval as printed: Wilson's bound at k = n is 100 less a rounding error.
        shown_low, shown_high = round(low, 1), round(high, 1)
        inside = "-" if paper == "" else (
            "yes" if shown_low <= float(paper) <= shown_high else "no")  # fmt: skip
        steps = f"{c['steps'] / k:.2f}" if k else "-"
        lines.append(
            f"| {c['assistant']} | {c['goal_set']} | {100 * k / n:.1f} ({low:.1f}-{high:.1f}) "
            f"| {', '.join(c['per_seed'])} | {steps} | {paper or '-'} | {inside} "
            f"| {c['paper_mean_steps'] or '-'} |"
        )
    return "\n".join(lines) + "\n"


SCENARIOS = {"corner": "Human in corner", "centre": "Human in centre"}


def section(title: str, paths: list[Path]) -> str:
    rows, seeds = pooled(paths)
    trials = sorted({int(_read(p)[0]["trials"]) for p in paths})
    parts = [f"## {title}\n\nSeeds {', '.join(seeds)}; "
             f"{'/'.join(map(str, trials))} trials per scenario and seed.\n"]  # fmt: skip
    for scenario, name in SCENARIOS.items():
        if any(r["scenario"] == scenario for r in rows):
            parts.append(f"### {name}\n\n" + table(rows, scenario))
    return "\n".join(parts)


def page(paths: list[Path], original: list[Path], out: Path) -> str:
    command = (
        f"python analysis/gridworld_seeds.py --out {shown(out)} "
        + " ".join(str(shown(p)) for p in paths)
        + ("" if not original else " --original-goal-draw " + " ".join(
            str(shown(p)) for p in original))
    )  # fmt: skip
    return (
        "# Gridworld over seeds (paper Table 1)\n\n"
        "Each seed is one `study-server gridworld --trials 100 --seed S` run (its own page: "
        "[gridworld.md](gridworld.md) for seed 0, the others in `gridworld-runs/`); the trials of "
        "every seed pooled, success % with its Wilson 95 % interval, and whether the paper's "
        "success % lies inside it. Mean steps count the step onto the goal (the paper's code "
        "counted one fewer: subtract 1 to compare).\n\n"
        + section("Goals drawn from every cell but the start (ours)", paths)
        + ("" if not original else "\n" + section(
            "Goals drawn as the original code drew them (`--original-goal-draw`)", original))
        + f"\nMade by `{command}`.\n"
    )  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("csv", type=Path, nargs="+", help="gridworld CSVs, one per seed")
    ap.add_argument("--original-goal-draw", type=Path, nargs="*", default=[],
                    help="gridworld CSVs of runs with --original-goal-draw")  # fmt: skip
    ap.add_argument("--out", type=Path, required=True, help="the Markdown page to write")
    args = ap.parse_args()
    text = page(args.csv, args.original_goal_draw, args.out)
    atomic_write_bytes(args.out, text.encode())
    print(text, end="")


if __name__ == "__main__":
    main()
