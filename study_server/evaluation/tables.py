"""The report's tables, computed from a loaded ``Dataset``: the paper's Tables 3 and 4 and more.

Each table is a list of already formatted string rows (fixed decimals, sorted), so the CSV bytes
depend only on the data: rerunning the analysis on the same folder gives identical files. A row
is a mapping from column name to cell, so code reads ``row["p"]``, never a position.
Percentages are in % (as the paper prints them); answers on the protocol's Likert scale.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from study_server import paper
from study_server.evaluation.load import MEASURED, PRACTICE, Dataset, Episode, Participant
from study_server.evaluation.stats import (
    fmt,
    fmt_p,
    paired_ttest,
    summarize,
)
from study_server.lander.env import OUTCOMES
from study_server.server.protocol import Protocol

Row = Mapping[str, str]


@dataclass(frozen=True)
class Table:
    """A named table of formatted cells: one mapping per row, keyed by the table's columns."""

    name: str  # file stem: <name>.csv
    columns: tuple[str, ...]
    rows: list[Row]

    def __post_init__(self) -> None:
        # A misspelt or forgotten column would otherwise surface as a KeyError far from its cause.
        for r in self.rows:
            if set(r) != set(self.columns):
                wrong = sorted(set(r) ^ set(self.columns))
                raise ValueError(f"table {self.name}: a row's columns differ in {wrong}")

    def csv_bytes(self) -> bytes:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(self.columns)
        w.writerows([r[c] for c in self.columns] for r in self.rows)
        return buf.getvalue().encode("utf-8")

    def markdown(self, columns: Sequence[str] | None = None, headers: Sequence[str] = ()) -> str:
        cols = list(columns or self.columns)
        head = list(headers) or cols
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in self.rows:
            lines.append("| " + " | ".join(r[c].replace("|", "\\|") for c in cols) + " |")
        return "\n".join(lines)

    def by(self, column: str) -> dict[str, Row]:
        """The rows keyed by ``column``, whose values must be unique."""
        out = {r[column]: r for r in self.rows}
        if len(out) != len(self.rows):
            raise ValueError(f"table {self.name}: column {column} repeats a value")
        return out


@dataclass(frozen=True)
class Roles:
    """Which condition is the paper's "Emp" and which its "No-Emp" baseline."""

    treatment: str
    baseline: str

    @classmethod
    def of(cls, protocol: Protocol) -> Roles:
        names = protocol.condition_names
        # The sweep's and the copilot's own rule for a condition with the bonus (one definition).
        emp = [c for c in names if protocol.control(c).uses_bonus]
        base = [c for c in names if not protocol.control(c).uses_bonus]
        if len(emp) == 1 and len(base) == 1:
            return cls(emp[0], base[0])
        return cls(names[0], names[1])  # no c_emp contrast: file order (documented in report)

    @property
    def conditions(self) -> tuple[str, str]:
        """Baseline first, as the paper's Table 3 prints them."""
        return (self.baseline, self.treatment)

    def paper_key(self, condition: str) -> str | None:
        return {self.treatment: "emp", self.baseline: "noemp"}.get(condition)


def pct(k: int, n: int) -> float | None:
    return 100.0 * k / n if n else None


def block_episodes(p: Participant, condition: str) -> list[Episode]:
    """``p``'s counted episodes of ``condition`` (the quality rules' left-out ones are not)."""
    return [e for e in p.episodes if e.condition == condition and e.counted]


def success_pct(p: Participant, condition: str) -> float | None:
    eps = block_episodes(p, condition)
    return pct(sum(e.success for e in eps), len(eps))


def participants_table(ds: Dataset) -> Table:
    cols = (
        "participant",
        "included",
        "exclusion",
        "reason",
        "order",
        "labels",
        "protocol_sha256",
        "code_version",
        "rrd_sha256",
    )
    rows: list[Row] = []
    for p in ds.included:
        labels = ";".join(f"{c}={lab}" for c, lab in sorted(p.record.labels.items()))
        rows.append(
            {
                "participant": p.pid,
                "included": "yes",
                "exclusion": "",
                "reason": "",
                "order": ">".join(p.record.order),
                "labels": labels,
                "protocol_sha256": p.record.protocol_sha256,
                "code_version": p.record.code_version,
                "rrd_sha256": p.rrd_sha256,
            }
        )
    for e in ds.excluded:
        rows.append(
            dict.fromkeys(cols, "")
            | {"participant": e.pid, "included": "no", "exclusion": e.kind, "reason": e.reason}
        )
    rows.sort(key=lambda r: int(r["participant"][1:]))
    return Table("participants", cols, rows)


def per_participant_table(ds: Dataset, roles: Roles) -> Table:
    cols = (
        "participant",
        "order",
        "block",
        "condition",
        "label",
        "episodes",
        "success",
        "success_pct",
        *OUTCOMES[1:],
        "mean_steps_to_land",
    )
    rows: list[Row] = []
    for p in ds.included:
        for cond in (PRACTICE, *roles.conditions):
            eps = block_episodes(p, cond)
            n = len(eps)
            counts = {o: sum(e.outcome == o for e in eps) for o in OUTCOMES}
            landed = [e.steps for e in eps if e.success]
            rows.append(
                {
                    "participant": p.pid,
                    "order": ">".join(p.record.order),
                    "block": str(eps[0].block) if eps else "",
                    "condition": cond,
                    "label": (eps[0].label or "") if eps else "",
                    "episodes": str(n),
                    "success": str(counts["success"]),
                    "success_pct": fmt(pct(counts["success"], n), 2),
                    **{o: str(counts[o]) for o in OUTCOMES[1:]},
                    "mean_steps_to_land": fmt(summarize(landed).mean, 1),
                }
            )
    return Table("per_participant", cols, rows)


def table3(ds: Dataset, roles: Roles) -> tuple[Table, Table]:
    """(success per condition: mean +/- sd over participants, paired t-test treatment - base)."""
    cols = (
        "condition",
        "role",
        "n",
        "mean_success_pct",
        "sd_success_pct",
        "paper_mean_pct",
        "paper_sd_pct",
    )
    ours = paper.USER_STUDY_SUCCESS
    rows: list[Row] = []
    for cond in (PRACTICE, *roles.conditions):
        vals = [v for p in ds.included if (v := success_pct(p, cond)) is not None]
        s = summarize(vals)
        key = roles.paper_key(cond)
        theirs = {"emp": ours.emp, "noemp": ours.noemp}.get(key or "")
        theirs_mean, theirs_sd = (theirs.mean, theirs.sd) if theirs else (None, None)
        rows.append(
            {
                "condition": cond,
                "role": {"emp": "treatment", "noemp": "baseline"}.get(key or "", "practice (solo)"),
                "n": str(s.n),
                "mean_success_pct": fmt(s.mean, 2),
                "sd_success_pct": fmt(s.sd, 2),
                "paper_mean_pct": fmt(theirs_mean, 1),
                "paper_sd_pct": fmt(theirs_sd, 1),
            }
        )
    success = Table("table3_success", cols, rows)

    pairs = [
        (a, b)
        for p in ds.included
        if (a := success_pct(p, roles.treatment)) is not None
        and (b := success_pct(p, roles.baseline)) is not None
    ]
    t = paired_ttest([a for a, _ in pairs], [b for _, b in pairs])
    tcols = ("comparison", "n", "mean_diff_pct", "sd_diff_pct", "t", "df", "p", "note", "paper_p")
    trow = {
        "comparison": f"{roles.treatment} - {roles.baseline}",
        "n": str(t.n),
        "mean_diff_pct": fmt(t.mean_diff, 2),
        "sd_diff_pct": fmt(t.sd_diff, 2),
        "t": fmt(t.t, 4),
        "df": "n/a" if t.df is None else str(t.df),
        "p": fmt_p(t.p),
        "note": t.note,
        "paper_p": ours.p,
    }
    return success, Table("table3_ttest", tcols, [trow])


def outcomes_table(ds: Dataset, roles: Roles) -> Table:
    """Outcome rates per condition (mean +/- sd over participants) and steps to land (pooled)."""
    # The original AvE code counted a timeout as a crash; the crash_or_timeout group gives that.
    groups = {o: (o,) for o in OUTCOMES} | {"crash_or_timeout": ("crash", "timeout")}
    cols = ["condition", "participants", "episodes"]
    for g in groups:
        cols += [f"{g}_pct_mean", f"{g}_pct_sd"]
    cols += ["landings", "mean_steps_to_land", "sd_steps_to_land"]
    rows: list[Row] = []
    for cond in (PRACTICE, *roles.conditions):
        per = [block_episodes(p, cond) for p in ds.included]
        per = [eps for eps in per if eps]
        row = {
            "condition": cond,
            "participants": str(len(per)),
            "episodes": str(sum(len(eps) for eps in per)),
        }
        for g, group in groups.items():
            s = summarize([pct(sum(e.outcome in group for e in eps), len(eps)) for eps in per])
            row |= {f"{g}_pct_mean": fmt(s.mean, 2), f"{g}_pct_sd": fmt(s.sd, 2)}
        landed = summarize([e.steps for eps in per for e in eps if e.success])
        row |= {
            "landings": str(landed.n),
            "mean_steps_to_land": fmt(landed.mean, 1),
            "sd_steps_to_land": fmt(landed.sd, 1),
        }
        rows.append(row)
    return Table("outcomes", tuple(cols), rows)


def episodes_table(ds: Dataset) -> Table:
    cols = (
        "participant",
        "block",
        "condition",
        "label",
        "episode",
        "attempt",
        "outcome",
        "steps",
        "return",
        "seed",
        "episode_key",
        *MEASURED,
        "excluded",
    )
    rows: list[Row] = [
        {
            "participant": e.pid,
            "block": str(e.block),
            "condition": e.condition,
            "label": e.label or "",
            "episode": str(e.episode),
            "attempt": str(e.attempt),
            "outcome": e.outcome,
            "steps": str(e.steps),
            "return": fmt(e.ret, 3),
            "seed": "" if e.seed is None else str(e.seed),
            "episode_key": e.key or "",
            **{m: _measured(getattr(e, m)) for m in MEASURED},
            "excluded": e.excluded,
        }
        for p in ds.included
        for e in p.episodes
    ]
    return Table("episodes", cols, rows)


def _measured(v: float | int | None) -> str:
    if v is None:
        return ""
    return str(v) if isinstance(v, int) else fmt(v, 2)


def excluded_episodes_table(ds: Dataset) -> Table:
    """Every episode of an included participant that the quality rules leave out, and why."""
    cols = ("participant", "block", "condition", "episode", "episode_key", "reason")
    rows: list[Row] = [
        {
            "participant": e.pid,
            "block": str(e.block),
            "condition": e.condition,
            "episode": str(e.episode),
            "episode_key": e.key or "",
            "reason": e.excluded,
        }
        for e in ds.excluded_episodes
    ]
    return Table("excluded_episodes", cols, rows)


def connections_table(ds: Dataset) -> Table:
    """Per participant (included or not): aborted episodes by reason, reloads, takeovers and
    disconnects of their page."""
    cols = (
        "participant",
        "included",
        "aborted",
        "aborted_by_page",
        "aborted_reasons",
        "reloads",
        "takeovers",
        "disconnects",
    )
    included = {p.pid for p in ds.included}
    rows: list[Row] = [
        {
            "participant": c.pid,
            "included": "yes" if c.pid in included else "no",
            "aborted": str(sum(c.aborted.values())),
            "aborted_by_page": str(c.page_aborts),
            "aborted_reasons": " ".join(f"{r}={n}" for r, n in c.aborted.items()),
            "reloads": str(c.reloads),
            "takeovers": str(c.takeovers),
            "disconnects": str(c.disconnects),
        }
        for c in sorted(ds.connections, key=lambda c: int(c.pid[1:]))
    ]
    return Table("connections", cols, rows)
