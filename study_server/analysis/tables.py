"""The report's tables, computed from a loaded ``Dataset``: the paper's Tables 3 and 4 and more.

Each table is a list of already formatted string rows (fixed decimals, sorted), so the CSV bytes
depend only on the data: rerunning the analysis on the same folder gives identical files.
Percentages are in % (as the paper prints them); answers on the protocol's Likert scale.
"""

from __future__ import annotations

import csv
import io
import string
from collections.abc import Sequence
from dataclasses import dataclass

from study_server.analysis.load import PRACTICE, Dataset, Episode, Participant
from study_server.analysis.stats import (
    bonferroni,
    cronbach_alpha,
    fmt,
    fmt_p,
    paired_ttest,
    summarize,
)
from study_server.lander.env import OUTCOMES
from study_server.server.protocol import Protocol

# Paper numbers (Du et al. 2020). Table 3: success % mean, sd.
PAPER_TABLE3 = {"noemp": (17.0, 9.0), "emp": (33.0, 7.0)}
PAPER_TABLE3_P = "< 0.0001"
# Table 4 per item text: (emp mean, no-emp mean, p, Bonferroni p).
PAPER_TABLE4 = {
    "I had sufficient control over the lander's movement.": (4.7, 3.6, 0.025, 0.175),
    "The copilot often overrode useful controls from me.": (4.5, 5.35, 0.053, 0.371),
    "The copilot did not provide enough assistance.": (3.0, 3.45, 0.14, 0.98),
    "The copilot provided too much assistance.": (3.15, 3.95, 0.12, 0.84),
    "The quality of the copilot improved over time.": (6.25, 5.75, 0.096, 0.672),
    "The copilot's actions made parts of the task easier.": (6.4, 5.55, 0.001, 0.007),
    "The copilot's assistance increased my performance at the task.": (6.4, 5.6, 0.032, 0.21),
}
# Simulation table (% success, 100 episodes, 10 seeds): no copilot, copilot no-emp, emp. Kept
# here, not in study_server.copilot.simulate (which uses it), so the analysis need not import
# torch (7 s on a loaded machine) just to print them.
PAPER_SIMULATION = {
    "full": (58.2, None, None),
    "noop": (0.0, 5.9, 9.7),
    "laggy": (11.9, 38.4, 37.3),
    "noisy": (11.6, 8.5, 30.7),
    "sensor": (0.0, 2.8, 10.8),
}
# Table 4 comparison pair: Cronbach's alpha, mean, sd, mode.
PAPER_COMPARISON = (0.96, 4.9, 2.0, 7)


@dataclass(frozen=True)
class Table:
    name: str  # file stem: <name>.csv
    columns: tuple[str, ...]
    rows: list[tuple[str, ...]]

    def csv_bytes(self) -> bytes:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(self.columns)
        w.writerows(self.rows)
        return buf.getvalue().encode("utf-8")

    def markdown(self, columns: Sequence[str] | None = None, headers: Sequence[str] = ()) -> str:
        cols = list(columns or self.columns)
        idx = [self.columns.index(c) for c in cols]
        head = list(headers) or cols
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in self.rows:
            lines.append("| " + " | ".join(r[i].replace("|", "\\|") for i in idx) + " |")
        return "\n".join(lines)

    def column(self, name: str) -> list[str]:
        i = self.columns.index(name)
        return [r[i] for r in self.rows]


@dataclass(frozen=True)
class Roles:
    """Which condition is the paper's "Emp" and which its "No-Emp" baseline."""

    treatment: str
    baseline: str

    @classmethod
    def of(cls, protocol: Protocol) -> Roles:
        names = protocol.condition_names
        emp = [c for c in names if protocol.conditions[c].c_emp > 0]
        base = [c for c in names if protocol.conditions[c].c_emp == 0]
        if len(emp) == 1 and len(base) == 1:
            return cls(emp[0], base[0])
        return cls(names[0], names[1])  # no c_emp contrast: file order (documented in report)

    @property
    def conditions(self) -> tuple[str, str]:
        """Baseline first, as the paper's Table 3 prints them."""
        return (self.baseline, self.treatment)

    def paper_key(self, condition: str) -> str | None:
        return {self.treatment: "emp", self.baseline: "noemp"}.get(condition)


def _pct(k: int, n: int) -> float | None:
    return 100.0 * k / n if n else None


def block_episodes(p: Participant, condition: str) -> list[Episode]:
    return [e for e in p.episodes if e.condition == condition]


def success_pct(p: Participant, condition: str) -> float | None:
    eps = block_episodes(p, condition)
    return _pct(sum(e.success for e in eps), len(eps))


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
    rows = []
    for p in ds.included:
        labels = ";".join(f"{c}={lab}" for c, lab in sorted(p.record.labels.items()))
        rows.append(
            (
                p.pid,
                "yes",
                "",
                "",
                ">".join(p.record.order),
                labels,
                p.record.protocol_sha256,
                p.record.code_version,
                p.rrd_sha256,
            )
        )
    for e in ds.excluded:
        rows.append((e.pid, "no", e.kind, e.reason, "", "", "", "", ""))
    rows.sort(key=lambda r: int(r[0][1:]))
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
    rows = []
    for p in ds.included:
        for cond in (PRACTICE, *roles.conditions):
            eps = block_episodes(p, cond)
            n = len(eps)
            counts = {o: sum(e.outcome == o for e in eps) for o in OUTCOMES}
            landed = [e.steps for e in eps if e.success]
            steps = summarize(landed).mean
            block = str(eps[0].block) if eps else ""
            label = (eps[0].label or "") if eps else ""
            rows.append(
                (
                    p.pid,
                    ">".join(p.record.order),
                    block,
                    cond,
                    label,
                    str(n),
                    str(counts["success"]),
                    fmt(_pct(counts["success"], n), 2),
                    *(str(counts[o]) for o in OUTCOMES[1:]),
                    fmt(steps, 1),
                )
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
    rows = []
    for cond in (PRACTICE, *roles.conditions):
        vals = [v for p in ds.included if (v := success_pct(p, cond)) is not None]
        s = summarize(vals)
        key = roles.paper_key(cond)
        paper = PAPER_TABLE3.get(key or "", (None, None))
        role = {"emp": "treatment", "noemp": "baseline"}.get(key or "", "practice (solo)")
        rows.append(
            (cond, role, str(s.n), fmt(s.mean, 2), fmt(s.sd, 2), fmt(paper[0], 1), fmt(paper[1], 1))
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
    trow = (
        f"{roles.treatment} - {roles.baseline}",
        str(t.n),
        fmt(t.mean_diff, 2),
        fmt(t.sd_diff, 2),
        fmt(t.t, 4),
        "n/a" if t.df is None else str(t.df),
        fmt_p(t.p),
        t.note,
        PAPER_TABLE3_P,
    )
    return success, Table("table3_ttest", tcols, [trow])


def outcomes_table(ds: Dataset, roles: Roles) -> Table:
    """Outcome rates per condition (mean +/- sd over participants) and steps to land (pooled)."""
    cols = ["condition", "participants", "episodes"]
    for o in OUTCOMES:
        cols += [f"{o}_pct_mean", f"{o}_pct_sd"]
    # The original AvE code counted a timeout as a crash; this column gives its grouping.
    cols += [
        "crash_or_timeout_pct_mean",
        "crash_or_timeout_pct_sd",
        "landings",
        "mean_steps_to_land",
        "sd_steps_to_land",
    ]
    rows = []
    for cond in (PRACTICE, *roles.conditions):
        per = [block_episodes(p, cond) for p in ds.included]
        per = [eps for eps in per if eps]
        row = [cond, str(len(per)), str(sum(len(eps) for eps in per))]
        for group in [(o,) for o in OUTCOMES] + [("crash", "timeout")]:
            s = summarize([_pct(sum(e.outcome in group for e in eps), len(eps)) for eps in per])
            row += [fmt(s.mean, 2), fmt(s.sd, 2)]
        landed = summarize([e.steps for eps in per for e in eps if e.success])
        row += [str(landed.n), fmt(landed.mean, 1), fmt(landed.sd, 1)]
        rows.append(tuple(row))
    return Table("outcomes", tuple(cols), rows)


def _norm(text: str) -> str:
    return " ".join(text.split()).lower()


def survey_by_condition(ds: Dataset) -> dict[str, dict[str, dict[str, int]]]:
    """answers[item id][condition][pid] for the per-copilot items (labels mapped back)."""
    out: dict[str, dict[str, dict[str, int]]] = {}
    for p in ds.included:
        cond_of = {lab: c for c, lab in p.record.labels.items()}
        for it in p.protocol.survey_per_copilot:
            for lab, cond in cond_of.items():
                v = p.survey.get(f"{lab}.{it.id}")
                if v is not None:
                    out.setdefault(it.id, {}).setdefault(cond, {})[p.pid] = v
    return out


def comparison_answers(ds: Dataset) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    for p in ds.included:
        for it in p.protocol.survey_comparison:
            if it.id in p.survey:
                out.setdefault(it.id, {})[p.pid] = p.survey[it.id]
    return out


def comparison_direction(protocol: Protocol, item_id: str) -> str:
    """Which condition a high answer favours: the first ``{condition}`` slot of the wording."""
    it = next(i for i in protocol.survey_comparison if i.id == item_id)
    slots = [f for _, f, _, _ in string.Formatter().parse(it.text) if f]
    return slots[0] if slots else ""


def table4(ds: Dataset, roles: Roles) -> tuple[Table, Table]:
    """(per-copilot items: means, paired t-test, Bonferroni; comparison items)."""
    proto = ds.protocol
    answers = survey_by_condition(ds)
    items = proto.survey_per_copilot if proto else ()
    m = len(items)
    cols = (
        "item",
        "text",
        "n",
        f"mean_{roles.treatment}",
        f"sd_{roles.treatment}",
        f"mean_{roles.baseline}",
        f"sd_{roles.baseline}",
        "t",
        "p",
        "p_bonferroni",
        "note",
        "paper_mean_emp",
        "paper_mean_noemp",
        "paper_p",
        "paper_p_bonferroni",
    )
    rows = []
    for it in items:
        by = answers.get(it.id, {})
        a_by, b_by = by.get(roles.treatment, {}), by.get(roles.baseline, {})
        pids = sorted(set(a_by) & set(b_by))
        a, b = [a_by[p] for p in pids], [b_by[p] for p in pids]
        t = paired_ttest(a, b)
        sa, sb = summarize(a), summarize(b)
        # Matched on the wording (the protocol's ids are ours, the texts are the paper's).
        paper = next((v for k, v in PAPER_TABLE4.items() if _norm(k) == _norm(it.text)), None)
        pe, pn, pp, pb = paper if paper else (None, None, None, None)
        rows.append(
            (
                it.id,
                it.text,
                str(len(pids)),
                fmt(sa.mean, 2),
                fmt(sa.sd, 2),
                fmt(sb.mean, 2),
                fmt(sb.sd, 2),
                fmt(t.t, 4),
                fmt_p(t.p),
                fmt_p(bonferroni(t.p, m)),
                t.note,
                fmt(pe, 2),
                fmt(pn, 2),
                fmt(pp, 3),
                fmt(pb, 3),
            )
        )
    per_item = Table("table4_survey", cols, rows)

    comp = comparison_answers(ds)
    citems = proto.survey_comparison if proto else ()
    ccols = (
        "item",
        "text",
        "favours",
        "n",
        "mean",
        "sd",
        "mode",
        "mode_ties",
        "cronbach_alpha",
        "note",
        "paper_alpha",
        "paper_mean",
        "paper_sd",
        "paper_mode",
    )
    crows = []
    for it in citems:
        s = summarize([comp.get(it.id, {})[p] for p in sorted(comp.get(it.id, {}))])
        crows.append(
            (
                it.id,
                it.text,
                comparison_direction(proto, it.id),
                str(s.n),
                fmt(s.mean, 2),
                fmt(s.sd, 2),
                fmt(s.mode, 0),
                " ".join(fmt(v, 0) for v in s.mode_ties),
                "",
                "",
                "",
                "",
                "",
                "",
            )
        )
    if citems:
        pids = sorted(set.intersection(*[set(comp.get(it.id, {})) for it in citems]))
        matrix = [[comp[it.id][p] for p in pids] for it in citems]
        alpha = cronbach_alpha(matrix) if pids else cronbach_alpha([[]] * len(citems))
        # The paper reports one mean +/- sd and mode for the pair: over all answers to both.
        pooled = summarize([v for row in matrix for v in row])
        pa, pm, ps, pmode = PAPER_COMPARISON
        crows.append(
            (
                "all",
                "+".join(it.id for it in citems),
                "",
                str(len(pids)),
                fmt(pooled.mean, 2),
                fmt(pooled.sd, 2),
                fmt(pooled.mode, 0),
                " ".join(fmt(v, 0) for v in pooled.mode_ties),
                fmt(alpha.alpha, 4),
                alpha.note,
                fmt(pa, 2),
                fmt(pm, 1),
                fmt(ps, 1),
                str(pmode),
            )
        )
    return per_item, Table("table4_comparison", ccols, crows)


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
    )
    rows = [
        (
            e.pid,
            str(e.block),
            e.condition,
            e.label or "",
            str(e.episode),
            str(e.attempt),
            e.outcome,
            str(e.steps),
            fmt(e.ret, 3),
            "" if e.seed is None else str(e.seed),
            e.key or "",
        )
        for p in ds.included
        for e in p.episodes
    ]
    return Table("episodes", cols, rows)
