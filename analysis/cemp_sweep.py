"""Summarise `study-server simulate` runs that differ only in --c-emp: one row per c_emp.

    .venv/bin/python analysis/cemp_sweep.py --pilot noisy --out docs/results/simulation-cemp.md \
        docs/results/simulation.csv docs/results/simulation-cemp0.01.csv ...

Each CSV is one simulate run (its emp copilots share one c_emp; its no-emp twins are the same
copilots in every run, which the script checks by checkpoint hash). Per c_emp: emp and no-emp
success (mean ± sd over seeds), the per-seed difference and its paired t-test, how the emp
episodes ended, and the bonus's share of the training return, from the emp copilots' manifests
(per training episode: c_emp * mean_bonus * (steps - 1) / |return|, median over all episodes).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from study_server.evaluation.simulation import (
    SimulationRow,
    mean_sd,
    mean_sd_text,
    read_rows,
    row_manifest,
)
from study_server.evaluation.stats import paired_ttest
from study_server.provenance import atomic_write_bytes

REPO = Path(__file__).resolve().parent.parent


def _rows(path: Path, pilot: str) -> dict[str, dict[int, SimulationRow]]:
    out: dict[str, dict[int, SimulationRow]] = {}
    for r in read_rows(path):
        if r.pilot == pilot:
            out.setdefault(r.condition, {})[r.seed] = r
    if not {"noemp", "emp"} <= out.keys():
        raise SystemExit(f"{path}: no noemp/emp rows for pilot {pilot}")
    return out


def _manifest(row: SimulationRow, csv_path: Path) -> dict:
    # In a clean clone (checkpoints not in git), the ``<csv name>-copilots/`` folder beside the CSV.
    return row_manifest(row, csv_path.with_name(f"{csv_path.stem}-copilots"))


def _bonus_share(emp_rows: dict[int, SimulationRow], csv_path: Path) -> float:
    shares = []
    for r in emp_rows.values():
        manifest = _manifest(r, csv_path)
        c = float(manifest["config"]["c_emp"])
        for e in manifest["episodes"]:
            if e["return"]:
                shares.append(c * e["mean_bonus"] * max(e["steps"] - 1, 1) / abs(e["return"]))
    return float(np.median(shares)) if shares else float("nan")


def summarise(paths: list[Path], pilot: str) -> str:
    runs = []
    noemp_hashes = None
    for path in paths:
        rows = _rows(path, pilot)
        seeds = sorted(rows["emp"])
        if sorted(rows["noemp"]) != seeds:
            raise SystemExit(f"{path}: emp and noemp seeds differ")
        hashes = {s: rows["noemp"][s].checkpoint_sha256 for s in seeds}
        if noemp_hashes is not None and hashes != noemp_hashes:
            raise SystemExit(f"{path}: its no-emp copilots are not the other runs' (sha256)")
        noemp_hashes = hashes
        c_emp = {rows["emp"][s].c_emp for s in seeds}
        if len(c_emp) != 1:
            raise SystemExit(f"{path}: emp copilots with several c_emp values {sorted(c_emp)}")
        runs.append((c_emp.pop(), path, rows, seeds))
    runs.sort(key=lambda r: r[0])
    lines = [
        "| c_emp | seeds | no emp | emp | emp - no emp per seed | paired t (p) "
        "| emp: crash / off screen / timeout % | bonus share of return (median) | run |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c_emp, path, rows, seeds in runs:
        emp = np.array([rows["emp"][s].success_pct for s in seeds])
        noemp = np.array([rows["noemp"][s].success_pct for s in seeds])
        test = paired_ttest(emp, noemp)
        p = f"{test.t:+.2f} ({test.p:.2f})" if test.p is not None else test.note
        ends = [
            np.mean([getattr(rows["emp"][s], k) for s in seeds])
            for k in ("crash_pct", "off_screen_pct", "timeout_pct")
        ]
        diffs = ", ".join(f"{d:+.0f}" for d in emp - noemp)
        lines.append(
            f"| {c_emp:g} | {len(seeds)} | {mean_sd_text(*mean_sd(noemp))} "
            f"| {mean_sd_text(*mean_sd(emp))} | {diffs} | {p} "
            f"| {ends[0]:.1f} / {ends[1]:.1f} / {ends[2]:.1f} "
            f"| {100 * _bonus_share(rows['emp'], path):.2f} % | `{path.relative_to(REPO)}` |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("csv", type=Path, nargs="+", help="simulate CSVs, one per c_emp")
    ap.add_argument("--pilot", default="noisy")
    ap.add_argument("--out", type=Path, help="write the table here (else print it)")
    args = ap.parse_args()
    table = summarise([p.resolve() for p in args.csv], args.pilot)
    if args.out is None:
        print(table, end="")
        return
    atomic_write_bytes(args.out, page(args.csv, args.pilot, table, args.out).encode())


def page(csvs: list[Path], pilot: str, table: str, out: Path) -> str:
    """The Markdown file ``--out`` writes: what it is, the table, the command that made it."""
    rel = [str(p.resolve().relative_to(REPO)) for p in csvs]
    out = out.resolve()
    where = out.relative_to(REPO) if out.is_relative_to(REPO) else out
    command = f"python analysis/cemp_sweep.py --pilot {pilot} --out {where} " + " ".join(rel)
    return (
        f"# Simulation: the {pilot.capitalize()} pilot's copilots across c_emp\n\n"
        "Each row is one `study-server simulate` run (its command is in its own .md beside the "
        "CSV): the same no-emp copilots, emp copilots trained with that c_emp (estimator "
        "`pooled`), 100 frozen evaluation episodes per cell; success in %, mean ± sd over seeds. "
        "The bonus share is c_emp * bonus summed over a training episode / |its return|, median "
        "over all training episodes of the emp copilots (from their manifests).\n\n"
        + table
        + f"\nMade by `{command}`.\n"
    )


if __name__ == "__main__":
    main()
