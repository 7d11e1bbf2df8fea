"""The original code versus the fix (issue 14): what the original's switches do to the paper's
simulation results, paired on seed, from `study-server simulate` runs.

    .venv/bin/python analysis/original_vs_fixed.py --out docs/results/original-vs-fixed.md \
        docs/results/original-noisy-shadow.csv docs/results/original-noisy-in_place_original.csv \
        docs/results/original-noisy-in_place_contacts_restored.csv ...

Each CSV is one simulate run (the grid's commands: `analysis/sweeps/original.toml`); its run
record's `original` names its switches (`OriginalModes`), and one pilot's runs must share their
seeds. The no-emp copilots of the rollout modes are the same trainings (no bonus, no rollouts),
which the script checks by checkpoint sha256. Two outcomes per copilot, side by side:

- evaluation: `success_pct` of its frozen evaluation episodes with the run's switches (no
  bonus is computed there, so a success is a landing: `landing_pct`);
- training: its last 100 training episodes, success as the original counted it (the contact
  flags the in-place rollouts may have left) and true landings (the env's own rule on the
  contacts its physics made), from the manifest (`train_success_last_100`,
  `train_landing_last_100`).

Every contrast is a mean of per-seed differences in percentage points with its 95 % Student t
interval (`study_server.evaluation.stats.paired_interval`). The copilots' manifests are read beside
their checkpoints or, in a clone without the checkpoints, from `--manifests` (default: the
`original-copilots/` folder beside `--out`), for the trainings' wall time. With `--grid` (the
sweep's grid file), the page also names the grid's sets of switches that have no simulate run on
it yet, so a page made while the sweep is still going says what it waits for.

Below the contrasts, how strong each evaluation contrast is (its paired t p-value, that p
adjusted by Holm over the page's family of evaluation contrasts, the exact sign-flip p-value and
the effect detectable with 80 % power: `study_server.evaluation.paired_tests`), and what the page
does not test: every switch on in no arm, and the differences from the original that are not
switches (`original_vs_fixed_scope.py`, made from the page's own arms).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from original_vs_fixed_scope import not_tested, varied

from study_server.copilot.sweep_grid import GridError, load_grid
from study_server.evaluation.paired_tests import (
    detectable_effect,
    holm,
    sign_flip_floor,
    sign_flip_p,
)
from study_server.evaluation.simulation import (
    SimulationRow,
    SimulationRun,
    mean_sd,
    mean_sd_text,
    read_rows,
    row_manifest,
    run_path,
)
from study_server.evaluation.stats import PairedInterval, fmt_p, paired_interval, paired_ttest
from study_server.original_modes import EVERY_SWITCH, ROLLOUTS, OriginalModes
from study_server.paper import SIMULATION
from study_server.paths import shown
from study_server.provenance import atomic_write_bytes

REPO = Path(__file__).resolve().parent.parent
LEVEL = 0.95


@dataclass(frozen=True)
class Arm:
    """One simulate run: its switches, and its rows by condition and seed."""

    modes: OriginalModes
    path: Path
    run: SimulationRun
    rows: dict[str, dict[int, SimulationRow]]

    @property
    def label(self) -> str:
        return arm_label(self.modes)

    def order(self) -> tuple:
        m = self.modes
        return (m.pilot_queries_per_step, ROLLOUTS.index(m.rollouts), m.timeouts, m.history_reset)


def arm_label(modes: OriginalModes) -> str:
    """An arm's name on the page: its changed switches, or the one name of all of them."""
    return "every switch at once" if modes == EVERY_SWITCH else modes.label()


def load_arm(path: Path) -> tuple[str, Arm]:
    """``(pilot, arm)`` of one simulate CSV and its run record."""
    run = SimulationRun.read(run_path(path))
    rows: dict[str, dict[int, SimulationRow]] = {}
    pilots = set()
    for r in read_rows(path):
        if r.condition in ("noemp", "emp") and r.train_pilot is None:
            rows.setdefault(r.condition, {})[r.seed] = r
            pilots.add(r.pilot)
    if len(pilots) != 1 or rows.keys() != {"noemp", "emp"}:
        raise SystemExit(f"{path}: need noemp and emp rows of one pilot, got {sorted(pilots)}")
    if sorted(rows["noemp"]) != sorted(rows["emp"]):
        raise SystemExit(f"{path}: its emp and noemp seeds differ")
    return pilots.pop(), Arm(OriginalModes(**(run.original or {})), path, run, rows)


def _pct(value: float | None) -> float:
    return float("nan") if value is None else 100.0 * value


MEASURES = {
    # name: (what it is, the row's value in %)
    "eval": ("evaluation success %", lambda r: r.success_pct),
    "counted": ("training success % as counted", lambda r: _pct(r.train_success_last_100)),
    "landed": ("training true landings %", lambda r: _pct(r.train_landing_last_100)),
}


def _values(arm: Arm, condition: str, measure: str, seeds: list[int]) -> np.ndarray:
    get = MEASURES[measure][1]
    return np.array([get(arm.rows[condition][s]) for s in seeds], dtype=np.float64)


def _interval(iv: PairedInterval) -> str:
    if iv.mean_diff is None:
        return iv.note
    if iv.low is None:
        return f"{iv.mean_diff:+.1f} ({iv.note})"
    if iv.note:  # every seed's difference the same
        return f"{iv.mean_diff:+.1f} (every seed)"
    return f"{iv.mean_diff:+.1f} ({iv.low:+.1f} to {iv.high:+.1f})"


@dataclass(frozen=True)
class Contrast:
    name: str
    """What the difference measures."""
    a: tuple[OriginalModes, str]
    b: tuple[OriginalModes, str]
    summary: str | None = None
    """Its name in the page's summary (None: not in the summary)."""


CLEAN = OriginalModes()
IN_PLACE = OriginalModes(rollouts="in_place_original")
RESTORED = OriginalModes(rollouts="in_place_contacts_restored")
Q2 = OriginalModes(pilot_queries_per_step=2)

ORIGINAL_EFFECT = Contrast(
    "the original's emp effect: in-place rollouts' emp - no emp",
    (IN_PLACE, "emp"),
    (CLEAN, "noemp"),
    "the original's emp effect (in-place rollouts)",
)
ALL_EFFECT = Contrast(
    "every switch at once: all at once emp - all at once no emp",
    (EVERY_SWITCH, "emp"),
    (EVERY_SWITCH, "noemp"),
    "the emp effect with every original switch at once",
)
CONTRASTS = (
    ORIGINAL_EFFECT,
    Contrast("the bonus on a clean game: shadow emp - no emp", (CLEAN, "emp"), (CLEAN, "noemp"),
             "the bonus on a clean game"),
    Contrast("the perturbed game: in-place emp - shadow emp", (IN_PLACE, "emp"), (CLEAN, "emp"),
             "the perturbed game"),
    Contrast("of it, the stale contact flags: in-place emp - in-place, flags restored, emp",
             (IN_PLACE, "emp"), (RESTORED, "emp"), "the stale contact flags"),
    Contrast("of it, the rest: in-place, flags restored, emp - shadow emp", (RESTORED, "emp"),
             (CLEAN, "emp")),
    Contrast("the double query alone: q2 no emp - no emp", (Q2, "noemp"), (CLEAN, "noemp"),
             "the double query alone (no emp copilots)"),
    Contrast("the bonus with the double query: q2 emp - q2 no emp", (Q2, "emp"), (Q2, "noemp")),
    ALL_EFFECT,
    Contrast("the original pipeline without the bonus: all at once no emp - no emp",
             (EVERY_SWITCH, "noemp"), (CLEAN, "noemp"), "the original pipeline without the bonus"),
    Contrast("the original pipeline with the bonus: all at once emp - shadow emp",
             (EVERY_SWITCH, "emp"), (CLEAN, "emp")),
)  # fmt: skip


def _arms_by_modes(arms: list[Arm]) -> dict[OriginalModes, Arm]:
    out: dict[OriginalModes, Arm] = {}
    for arm in arms:
        if arm.modes in out:
            raise SystemExit(f"{arm.path} and {out[arm.modes].path}: the same switches twice")
        out[arm.modes] = arm
    return out


def _check_shared_noemp(arms: list[Arm], seeds: list[int]) -> None:
    """The rollout modes' no-emp copilots are one training per seed (no bonus, no rollouts)."""
    q1 = [a for a in arms if a.modes.pilot_queries_per_step == 1]
    for arm in q1[1:]:
        for s in seeds:
            if arm.rows["noemp"][s].checkpoint_sha256 != q1[0].rows["noemp"][s].checkpoint_sha256:
                raise SystemExit(
                    f"{arm.path}: its no-emp copilot of seed {s} is not {q1[0].path}'s (sha256)"
                )


@dataclass(frozen=True)
class Tested:
    """One contrast's evaluation differences, per seed, and their interval."""

    interval: PairedInterval
    differences: np.ndarray


def pilot_section(pilot: str, arms: list[Arm]) -> tuple[str, dict[str, Tested]]:
    """The pilot's tables, and its contrasts' evaluation differences by name (for the summary
    and the tests)."""
    arms = sorted(arms, key=Arm.order)
    seeds = sorted(arms[0].rows["emp"])
    for arm in arms[1:]:
        if sorted(arm.rows["emp"]) != seeds:
            raise SystemExit(f"{arm.path}: seeds {sorted(arm.rows['emp'])}, not {seeds}")
    _check_shared_noemp(arms, seeds)
    by_modes = _arms_by_modes(arms)
    lines = [
        f"## {pilot.capitalize()} ({len(seeds)} seeds: {', '.join(map(str, seeds))})",
        "",
        "Mean ± sd over seeds; the differences are per seed, mean (95 % interval), in points.",
        "",
        "| switches | no emp: eval % | emp: eval % | emp - no emp, eval | emp training: "
        "counted % | emp training: landings % | counted - landings | run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for arm in arms:
        ev = {c: _values(arm, c, "eval", seeds) for c in ("noemp", "emp")}
        counted = _values(arm, "emp", "counted", seeds)
        landed = _values(arm, "emp", "landed", seeds)
        lines.append(
            f"| {arm.label} | {mean_sd_text(*mean_sd(ev['noemp']))} "
            f"| {mean_sd_text(*mean_sd(ev['emp']))} "
            f"| {_interval(paired_interval(ev['emp'], ev['noemp'], LEVEL))} "
            f"| {mean_sd_text(*mean_sd(counted))} | {mean_sd_text(*mean_sd(landed))} "
            f"| {_interval(paired_interval(counted, landed, LEVEL))} "
            f"| `{shown(arm.path)}` |"
        )
    lines += [
        "",
        "| contrast | evaluation | training, as counted | training, true landings |",
        "|---|---|---|---|",
    ]
    found: dict[str, Tested] = {}
    for c in CONTRASTS:
        if c.a[0] not in by_modes or c.b[0] not in by_modes:
            continue
        cells = []
        for measure in MEASURES:
            a = _values(by_modes[c.a[0]], c.a[1], measure, seeds)
            b = _values(by_modes[c.b[0]], c.b[1], measure, seeds)
            iv = paired_interval(a, b, LEVEL)
            cells.append(_interval(iv))
            if measure == "eval":
                found[c.name] = Tested(iv, a - b)
        lines.append(f"| {c.name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n", found


def _commit(version: dict) -> str:
    """A manifest's ``code_version`` (``{"commit", "dirty"}``) as the page names it."""
    commit = (version.get("commit") or "unknown")[:12]
    return commit + (" (with uncommitted edits)" if version.get("dirty") else "")


def scale(arms: list[Arm], manifests: Path) -> str:
    """How much was trained and evaluated, and the wall time it took."""
    copilots: dict[str, dict] = {}
    for arm in arms:
        for by_seed in arm.rows.values():
            for r in by_seed.values():
                copilots.setdefault(r.checkpoint_sha256, row_manifest(r, manifests))
    steps = sum(int(m["env_steps"]) for m in copilots.values())
    train_h = sum(float(m["wall_seconds"]) for m in copilots.values()) / 3600
    episodes = sorted({int(m["episodes_done"]) for m in copilots.values()})
    eval_min = sum(a.run.wall_minutes for a in arms)
    evals = sorted({a.run.eval_episodes for a in arms})
    commits = sorted({_commit(m["code_version"]) for m in copilots.values()})
    return (
        f"{len(copilots)} copilots trained ({'/'.join(map(str, episodes))} episodes each, "
        f"{steps:,} env steps in all, {train_h:.1f} h of training wall time summed over the "
        f"trainings, which ran in parallel; a manifest's wall time counts the time its process "
        f"was paused, not the time between a kill and the resume); {len(arms)} simulate runs "
        f"({'/'.join(map(str, evals))} frozen evaluation episodes per cell, {eval_min:.0f} min). "
        f"Trained at commit {', '.join(commits)}.\n"
    )


def conclusion(found: dict[str, dict[str, Tested]], adjusted: dict[tuple, float | None]) -> str:
    """One sentence per pilot from its contrasts' evaluation intervals (those it has), each with
    its Holm-adjusted p (``adjusted``, by (pilot, contrast name))."""
    out = []
    for pilot, tested in found.items():
        parts = [
            f"{c.summary} {_interval(tested[c.name].interval)}"
            f"{_zero(tested[c.name].interval, adjusted.get((pilot, c.name)))}"
            for c in CONTRASTS
            if c.summary and c.name in tested
        ]
        if parts:
            against = "".join(
                _against_paper(pilot, tested[c.name].interval, whose)
                for c, whose in ((ORIGINAL_EFFECT, "the original's emp effect's"),
                                 (ALL_EFFECT, "the all-at-once emp effect's"))
                if c.name in tested
            )  # fmt: skip
            out.append(
                f"- {pilot.capitalize()}, evaluation success, points: " + "; ".join(parts) + "."
                + against
            )  # fmt: skip
    return "\n".join(out) + "\n"


def _zero(iv: PairedInterval, holm_p: float | None = None) -> str:
    """Whether the interval holds 0, and the Holm-adjusted p ("" where there is no interval)."""
    if iv.low is None:
        return ""
    where = "interval excludes 0" if iv.low > 0 or iv.high < 0 else "includes 0"
    return f" ({where}" + ("" if holm_p is None else f"; Holm-adjusted p {fmt_p(holm_p)}") + ")"


def tests_section(found: dict[str, dict[str, Tested]]) -> tuple[str, dict[tuple, float | None]]:
    """The table of how strong each evaluation contrast is, and the Holm-adjusted p-values by
    (pilot, contrast name): the family is every evaluation contrast on the page."""
    keys = [(pilot, name) for pilot, tested in found.items() for name in tested]
    t_tests = {}
    for pilot, name in keys:
        d = found[pilot][name].differences
        t_tests[pilot, name] = paired_ttest(d, np.zeros_like(d))
    adjusted = dict(zip(keys, holm([t_tests[k].p for k in keys]), strict=True))
    rows = []
    for pilot, name in keys:
        tested, t = found[pilot][name], t_tests[pilot, name]
        d = tested.differences
        mde = detectable_effect(d.size, t.sd_diff)
        rows.append(
            f"| {pilot.capitalize()} | {name} | {d.size} | {_interval(tested.interval)} "
            f"| {'n/a' if t.sd_diff is None else f'{t.sd_diff:.1f}'} | {fmt_p(t.p)} "
            f"| {fmt_p(adjusted[pilot, name])} | {fmt_p(sign_flip_p(d))} "
            f"| {'n/a' if mde is None else f'{mde:.1f}'} |"
        )
    sizes = sorted({found[p][n].differences.size for p, n in keys})
    floors = ", ".join(f"{sign_flip_floor(n):.3f} at {n} seeds" for n in sizes)
    text = (
        "## How strong each evaluation contrast is\n\n"
        f"The family: the {len(keys)} evaluation contrasts on this page. p: the two-sided paired "
        "t-test of the per-seed differences (the intervals' test); Holm: that p adjusted over "
        "the family (Holm's step-down, which keeps the chance of any false positive among them "
        "at 5 %); sign-flip: the exact two-sided p over the 2^n sign patterns of the per-seed "
        "differences, which needs no normality but cannot go below 2 / 2^n whatever the data "
        f"({floors}); detectable: the true difference a paired t-test at 5 % detects with 80 % "
        "power at this many seeds and this contrast's sd of differences (noncentral t). An "
        "interval that holds 0 and a detectable effect larger than the difference looked for "
        "say that the contrast is not resolved, not that it is 0.\n\n"
        "| pilot | contrast | seeds | mean (95 % interval) | sd of differences | p | Holm p "
        "| sign-flip p | detectable at 80 % |\n"
        "|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )
    return text, adjusted


def _against_paper(pilot: str, iv: PairedInterval, whose: str) -> str:
    """Where the paper's Table 2 emp - no emp falls against ``whose`` interval here."""
    cell = SIMULATION.get(pilot)
    if cell is None or cell.noemp is None or iv.low is None:
        return ""
    paper = cell.emp - cell.noemp
    where = "inside" if iv.low <= paper <= iv.high else "outside"
    return (
        f" The paper's Table 2 has emp - no emp {paper:+.1f} ({cell.emp} - {cell.noemp}, each the "
        f"best copilot of its selection), {where} {whose} interval here."
    )


def grid_arms(grid: Path) -> dict[str, list[OriginalModes]]:
    """The sets of switches the grid trains emp copilots with, by pilot, in the grid's order."""
    try:
        configs = load_grid(grid)
    except GridError as e:
        raise SystemExit(str(e)) from None
    out: dict[str, list[OriginalModes]] = {}
    for cfg in configs:
        if cfg.control().uses_bonus and cfg.original not in out.setdefault(cfg.pilot, []):
            out[cfg.pilot].append(cfg.original)
    return out


def still_to_run(by_pilot: dict[str, list[Arm]], grid: Path) -> str:
    """The grid's arms that have no simulate run on the page ("" when none)."""
    missing = []
    for pilot, modes in grid_arms(grid).items():
        have = {a.modes for a in by_pilot.get(pilot, [])}
        labels = [arm_label(m) for m in modes if m not in have]
        if labels:
            missing.append(f"- {pilot.capitalize()}: " + ", ".join(f"`{x}`" for x in labels))
    if not missing:
        return ""
    return (
        f"## Still to run\n\nThese sets of switches are in `{shown(grid)}` and have no "
        "simulate run on this page yet; the contrasts that need them are left out until they "
        "do:\n\n" + "\n".join(missing) + "\n\n"
    )


def page(csvs: list[Path], out: Path, manifests: Path, grid: Path | None = None) -> str:
    """The Markdown file ``--out`` writes."""
    by_pilot: dict[str, list[Arm]] = {}
    for path in csvs:
        pilot, arm = load_arm(path.resolve())
        by_pilot.setdefault(pilot, []).append(arm)
    sections, found = [], {}
    for pilot in sorted(
        by_pilot, key=lambda p: ("noisy", "laggy").index(p) if p in ("noisy", "laggy") else 2
    ):
        text, found[pilot] = pilot_section(pilot, by_pilot[pilot])
        sections.append(text)
    arms = [a for group in by_pilot.values() for a in group]
    tests, adjusted = tests_section(found)
    modes = {pilot: [a.modes for a in group] for pilot, group in by_pilot.items()}
    selected = {
        pilot: [row_manifest(r, manifests) for a in group if a.modes.is_clean
                for by_seed in a.rows.values() for r in by_seed.values()]
        for pilot, group in by_pilot.items()
    }  # fmt: skip
    untested = not_tested(modes, selected, [a.run.full_pilot for a in arms])
    where = str(shown(out))
    command = (
        f"python analysis/original_vs_fixed.py --out {where}"
        + ("" if manifests == _default_manifests(out) else f" --manifests {shown(manifests)}")
        + ("" if grid is None else f" --grid {shown(grid)}")
        + " "
        + " ".join(str(shown(p)) for p in csvs)
    )
    return (
        "# The original code versus the fix\n\n"
        "The original code's behaviours (github.com/yuqingd/ave; `OriginalModes`, "
        "`docs/paper.md` \"What the original code did differently\") switched back on in "
        "copilot training. " + varied(modes) + " Evaluation: frozen episodes with the run's "
        "switches (a success there is a true landing). Training: the emp copilots' last 100 "
        "training episodes, success as the original counted it beside the true landings. "
        "Pilots alone under the switches that can act on one: "
        "[original-alone.md](original-alone.md); the original's own full pilots, one per "
        "seed: [original-full-pilots.md](original-full-pilots.md).\n\n"
        "Scale: " + scale(arms, manifests) + "\n"
        + ("" if grid is None else still_to_run(by_pilot, grid))
        + "## Summary\n\n" + conclusion(found, adjusted) + "\n"
        + "\n".join(sections) + "\n" + tests + "\n" + untested
        + f"\nMade by `{command}`.\n"
    )  # fmt: skip


def _default_manifests(out: Path) -> Path:
    return out.resolve().parent / "original-copilots"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("csv", type=Path, nargs="+", help="simulate CSVs, one per set of switches")
    ap.add_argument("--out", type=Path, required=True, help="the Markdown page to write")
    ap.add_argument("--manifests", type=Path, help="committed copilot manifests (default: "
                    "original-copilots/ beside --out)")  # fmt: skip
    ap.add_argument("--grid", type=Path, help="the sweep's grid file: the page names its sets of "
                    "switches that have no run here yet")  # fmt: skip
    args = ap.parse_args()
    manifests = (args.manifests or _default_manifests(args.out)).resolve()
    text = page(args.csv, args.out, manifests, args.grid and args.grid.resolve())
    atomic_write_bytes(args.out, text.encode())
    print(text, end="")


if __name__ == "__main__":
    main()
