"""The simulation table (paper Table 2): ``study-server simulate``'s CSV, its run record, its page.

``simulate`` writes one CSV row per (pilot, condition, seed) (``SimulationRow``) and a run record
beside it (``SimulationRun``: the command, its settings, code version, wall time); the page is
``simulation_page.page(rows, run, ...)`` of those two files alone, so it can be re-rendered from
what is committed. No torch here: the analysis imports it.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from study_server.evaluation.stats import fmt
from study_server.paths import PROJECT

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
    # Columns added for issue 14 (OPTIONAL_COLUMNS: written only where a row has them, so the
    # CSVs written before them read back to the same bytes).
    landing_pct: float | None = None
    """% of episodes that were landings: the env's success rule on the contacts its own physics
    made (``info["landed"]``), whatever an in-place bonus left in the contact flags."""
    success_not_landing_pct: float | None = None
    """% of episodes counted a success (the original's rule on the flags) that were no landing."""
    train_landing_last_100: float | None = None
    """The copilot's last 100 training episodes: share that were landings (beside
    ``train_success_last_100``, the successes as counted)."""
    train_pilot: str | None = None
    """The pilot the copilot was trained with, when not ``pilot`` (``simulate --metric paper``'s
    cross evaluation)."""
    original: str | None = None
    """The original code's switches the copilot trained and was evaluated with
    (``OriginalModes.label()``; empty: clean)."""


COLUMNS = tuple(f.name for f in fields(SimulationRow))
OPTIONAL_COLUMNS = (
    "landing_pct",
    "success_not_landing_pct",
    "train_landing_last_100",
    "train_pilot",
    "original",
)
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
    rows = list(rows)
    absent = {c for c in OPTIONAL_COLUMNS if all(getattr(r, c) is None for r in rows)}
    columns = [c for c in COLUMNS if c not in absent]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns)
    writer.writeheader()
    writer.writerows({c: getattr(r, c) for c in columns} for r in rows)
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
    metric: str = "per-pilot"
    """per-pilot: each pilot with its own copilots; paper: also every pilot with every pilot's
    copilots and the emp copilots over ``c_emps``, the best per evaluation pilot beside."""
    c_emps: tuple[float, ...] = ()
    """--metric paper: the emp copilots' c_emp sweep."""
    original: dict | None = None
    """The original code's switches of the run (``OriginalModes``; None: clean)."""

    def json_bytes(self) -> bytes:
        data = asdict(self)
        # Added for issue 14: left out at their defaults, so older records keep their bytes.
        for k, default in (("metric", "per-pilot"), ("c_emps", ()), ("original", None)):
            if data[k] == default or (k == "c_emps" and not data[k]):
                del data[k]
        return (json.dumps(data, indent=2) + "\n").encode()

    @classmethod
    def read(cls, path: Path) -> SimulationRun:
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
            data["c_emps"] = tuple(data.get("c_emps", ()))
            return cls(**{**data, "seeds": tuple(data["seeds"])})
        except (OSError, ValueError, TypeError, KeyError) as e:
            raise SystemExit(f"{path}: not a `study-server simulate` run record ({e})") from None


def row_manifest(row: SimulationRow, committed: Path) -> dict:
    """The manifest of ``row``'s copilot: beside its checkpoint (``row.checkpoint``, within the
    project), or, in a clean clone without the checkpoints, in the folder ``committed`` where the
    results keep them; a one-line SystemExit when it is in neither."""
    beside = (PROJECT / row.checkpoint).with_suffix(".json")
    for path in (beside, committed / beside.name):
        if path.exists():
            return json.loads(path.read_text())
    raise SystemExit(
        f"no manifest for {row.checkpoint} (looked at {beside}, {committed / beside.name})"
    )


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


# ------------------------------------------------------------------ the paper's metric


# ------------------------------------------------------------------ simulate's page
