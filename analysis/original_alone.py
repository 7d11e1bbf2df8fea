"""Pilots alone under the original code's switches that act on a pilot alone (issue 14).

    .venv/bin/python analysis/original_alone.py [--episodes 200] [--seed 0] [--workers 1] \
        [--full-pilot checkpoints/full_pilot.pt] [--out docs/results/original-alone.md]

No training: the Laggy, Noisy and full pilots fly alone (``evaluate_with_copilot`` without a
copilot, simulate's evaluation seeds) under each ``OriginalModes`` switch that can change a
pilot alone, every cell on the same episode seeds (paired). Success % with a Wilson 95 %
interval, beside the paper's Table 2 ("No Copilot", ``study_server.paper.SIMULATION``). The
page is a pure function of the arguments, the full pilot and the code: the same command writes
the same bytes.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from study_server import paper
from study_server.copilot.full_pilot import make_pilot
from study_server.copilot.sweep import parallel_map
from study_server.copilot.train import DEFAULT_ALPHA, evaluate_with_copilot, set_threads
from study_server.evaluation.stats import wilson
from study_server.original_modes import OriginalModes
from study_server.paths import FULL_PILOT, RESULTS
from study_server.provenance import atomic_write_bytes, sha256_file

REPO = Path(__file__).resolve().parent.parent
PILOTS = ("laggy", "noisy", "full")
# The switches that act on a pilot alone, and which pilots they can change: Noisy and the full
# pilot keep no memory between steps, so history_reset cannot change them (not run).
MODES = {
    "clean": (OriginalModes(), PILOTS),
    "timeouts = terminal": (OriginalModes(timeouts="terminal"), PILOTS),
    "history_reset = false": (OriginalModes(history_reset=False), ("laggy",)),
    "both": (OriginalModes(timeouts="terminal", history_reset=False), ("laggy",)),
    "full pilot epsilon = 0.02": (OriginalModes(full_pilot_epsilon=0.02), PILOTS),
}
DEFAULT_FULL = str(FULL_PILOT.relative_to(REPO))
ENDS = ("success", "crash", "off_screen", "timeout", "asleep_off_pad")  # the counts table's columns


@dataclass(frozen=True)
class Cell:
    pilot: str
    mode: str
    episodes: int
    seed: int
    full_pilot: str


def run_cell(cell: Cell) -> dict[str, int]:
    set_threads()
    modes = MODES[cell.mode][0]
    pilot = make_pilot(cell.pilot, cell.full_pilot, cell.seed, modes.full_pilot_epsilon)
    alpha = 1.0 if cell.pilot == "full" else DEFAULT_ALPHA[cell.pilot]
    episodes = evaluate_with_copilot(pilot, None, alpha, cell.episodes, cell.seed, original=modes)
    counts: dict[str, int] = {}
    for e in episodes:
        counts[e["outcome"]] = counts.get(e["outcome"], 0) + 1
    return counts


def page(results: dict[tuple[str, str], dict[str, int]], args, full_sha: str) -> str:
    command = (
        f"python analysis/original_alone.py --episodes {args.episodes} --seed {args.seed}"
        + (f" --full-pilot {args.full_pilot_rel}" if args.full_pilot_rel != DEFAULT_FULL else "")
        + f" --out {args.out_rel}"
    )
    lines = [
        "# Pilots alone under the original code's switches (issue 14)",
        "",
        f"Success % of {args.episodes} episodes per cell (Wilson 95 % interval), each pilot flying"
        " alone on simulate's evaluation seeds (seed "
        f"{args.seed}; every cell the same episodes), under each switch of `OriginalModes` that"
        " can act on a pilot alone. The paper's Table 2 in the last column.",
        "",
        "| pilot | " + " | ".join(MODES) + " | paper |",
        "|---|" + "---|" * (len(MODES) + 1),
    ]
    for pilot in PILOTS:
        cells = []
        for mode in MODES:
            counts = results.get((pilot, mode))
            if counts is None:
                cells.append("(= clean)")
                continue
            k = counts.get("success", 0)
            lo, hi = wilson(k, args.episodes)
            cells.append(f"{100 * k / args.episodes:.1f} ({lo:.1f}-{hi:.1f})")
        lines.append(f"| {pilot} | " + " | ".join(cells) + f" | {paper.SIMULATION[pilot].alone} |")
    lines += [
        "",
        "How the episodes ended (counts):",
        "",
        "| pilot | switch | success | crash | off screen | timeout | asleep off pad |",
        "|---|---|---|---|---|---|---|",
    ]
    for (pilot, mode), counts in results.items():
        ends = [str(counts.get(o, 0)) for o in ENDS]
        lines.append(f"| {pilot} | {mode} | " + " | ".join(ends) + " |")
    n = args.episodes
    clean = {p: 100 * results[p, "clean"].get("success", 0) / n for p in PILOTS}
    moved, beyond = [], []
    for (pilot, mode), counts in results.items():
        if mode == "clean":
            continue
        k = counts.get("success", 0)
        rate, (lo, hi) = 100 * k / n, wilson(k, n)
        theirs = paper.SIMULATION[pilot].alone
        toward = abs(rate - theirs) < abs(clean[pilot] - theirs)
        outside = not lo <= clean[pilot] <= hi
        where = "toward" if toward else "away from" if rate != clean[pilot] else "unchanged;"
        moved.append(
            f"{pilot}, {mode}: {clean[pilot]:.1f} -> {rate:.1f} % ({where} the paper's {theirs};"
            f" clean {'outside' if outside else 'inside'} this cell's interval)"
        )
        if toward and outside:
            beyond.append(f"{pilot} {mode}")
    verdict = (
        "No switch moves a pilot alone toward the paper's rates by more than the interval"
        if not beyond
        else "Moved toward the paper by more than the interval: " + ", ".join(beyond)
    )
    lines += [
        "",
        "## Reading",
        "",
        "- Against clean, on the same episodes: " + "; ".join(moved) + ".",
        f"- {verdict} (paper: Laggy {paper.SIMULATION['laggy'].alone} %,"
        f" Noisy {paper.SIMULATION['noisy'].alone} %).",
        "- `timeouts = terminal` acts on a pilot alone only through the step limit (999 agent"
        " steps instead of 1000, the original's counter counting reset's step); whether a timeout"
        " is terminal matters to learning only. `history_reset = false` acts on the Laggy pilot"
        " alone through its last action carried into the next episode: its first step then draws"
        " the lag too, so the rest of the episode's random stream differs as well. Noisy and the"
        " full pilot remember nothing, so it cannot change them (not run: `(= clean)`).",
        "- `pilot_queries_per_step = 2` does not apply here: the original queried a pilot twice"
        " only where a copilot shared control (its pilots alone ran on an env without"
        " `pilot_policy`, ave:run_scripts/train_copilot.py:113,127-130). `rollouts` needs a"
        " bonus, which no evaluation computes.",
        "- `full_pilot_epsilon = 0.02`: the full pilot under each pilot acts at random with"
        " that chance, as the original's did (docs/paper.md item 8). The original also trained"
        " one full pilot per run: `train-pilot --lr 1e-3 --steps 500000 --selection mean_reward"
        " --seed S` trains one as it did, and `--full-pilot` gives this page for it.",
        "",
        "## Setup",
        "",
        f"- Full pilot: `{args.full_pilot_rel}` (sha256 `{full_sha}`).",
        "- alpha is irrelevant without a copilot; episodes up to 1000 steps; seeds"
        f" `episode_seed({args.seed}, i, EVAL_STREAM, role)` for i < {args.episodes}, as"
        " `study-server simulate --seeds "
        f"{args.seed}` evaluates.",
        f"- Command: `{command}`",
        "",
    ]
    return "\n".join(lines)


def counts_on_page(text: str) -> dict[tuple[str, str], dict[str, int]]:
    """The outcome counts a page of this script reports ("How the episodes ended"), per cell in
    the page's order; ``page`` of them (with the page's arguments) is the page again."""
    rows = text.partition("How the episodes ended (counts):")[2].partition("\n## ")[0]
    out = {}
    for line in rows.strip().splitlines()[2:]:
        pilot, mode, *ends = (c.strip() for c in line.strip("|").split("|"))
        out[pilot, mode] = {o: int(n) for o, n in zip(ENDS, ends, strict=True) if int(n)}
    return out


def arguments(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", type=Path, default=RESULTS / "original-alone.md")
    parser.add_argument("--full-pilot", type=Path, default=FULL_PILOT, help="its checkpoint")
    args = parser.parse_args(argv)
    out = args.out.resolve()
    args.out_rel = out.relative_to(REPO) if out.is_relative_to(REPO) else out.name
    full = args.full_pilot.resolve()
    args.full_pilot_rel = str(full.relative_to(REPO) if full.is_relative_to(REPO) else full)
    return args


def cells_of(args: argparse.Namespace) -> list[Cell]:
    return [
        Cell(pilot, mode, args.episodes, args.seed, str(args.full_pilot.resolve()))
        for mode, (_, pilots) in MODES.items()
        for pilot in pilots
    ]


def main() -> None:
    args = arguments()
    cells = cells_of(args)
    counts = parallel_map(run_cell, cells, args.workers)
    results = {(c.pilot, c.mode): r for c, r in zip(cells, counts, strict=True)}
    ordered = {(p, m): results[p, m] for p in PILOTS for m in MODES if (p, m) in results}
    text = page(ordered, args, sha256_file(args.full_pilot.resolve()))
    atomic_write_bytes(args.out.resolve(), text.encode())
    print(text)


if __name__ == "__main__":
    main()
