"""The report's survey tables (the paper's Table 4), computed from a loaded ``Dataset``: the
per-copilot items with each participant's labels mapped back to conditions, and the comparison
items turned so that a high answer favours the treatment. Rows are formatted strings as in
``tables.py``."""

from __future__ import annotations

from study_server import paper
from study_server.evaluation.load import Dataset
from study_server.evaluation.stats import (
    bonferroni,
    cronbach_alpha,
    fmt,
    fmt_p,
    paired_ttest,
    summarize,
)
from study_server.evaluation.tables import Roles, Row, Table
from study_server.server.protocol import slots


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


def comparison_answers(ds: Dataset, roles: Roles) -> dict[str, dict[str, int]]:
    """answers[item id][pid] of the comparison items, each mapped so that a high answer favours
    ``roles.treatment``: an item the participant read naming the other condition first (as
    written, or reversed for them: ``ParticipantRecord.comparison_reversed``) counts as
    k + 1 - a on its k-point scale. Items that name no condition are kept as answered."""
    out: dict[str, dict[str, int]] = {}
    for p in ds.included:
        for it in p.protocol.survey_comparison:
            if it.id not in p.survey:
                continue
            a = p.survey[it.id]
            first = shown_first(it.text, p.record.comparison_reversed)
            favours = first is None or first == roles.treatment
            out.setdefault(it.id, {})[p.pid] = a if favours else it.scale + 1 - a
    return out


def shown_first(template: str, reversed_: bool) -> str | None:
    """The condition a participant read first in a comparison item (a high answer favours it):
    the template's first slot, or its second when the item was reversed for them."""
    named = slots(template)
    if not named:
        return None
    return named[1] if reversed_ and len(named) > 1 else named[0]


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
    rows: list[Row] = []
    for it in items:
        by = answers.get(it.id, {})
        a_by, b_by = by.get(roles.treatment, {}), by.get(roles.baseline, {})
        pids = sorted(set(a_by) & set(b_by))
        a, b = [a_by[p] for p in pids], [b_by[p] for p in pids]
        t = paired_ttest(a, b)
        sa, sb = summarize(a), summarize(b)
        # Matched on the wording (the protocol's ids are ours, the texts are the paper's).
        theirs = next((v for k, v in paper.SURVEY.items() if _norm(k) == _norm(it.text)), None)
        rows.append(
            {
                "item": it.id,
                "text": it.text,
                "n": str(len(pids)),
                f"mean_{roles.treatment}": fmt(sa.mean, 2),
                f"sd_{roles.treatment}": fmt(sa.sd, 2),
                f"mean_{roles.baseline}": fmt(sb.mean, 2),
                f"sd_{roles.baseline}": fmt(sb.sd, 2),
                "t": fmt(t.t, 4),
                "p": fmt_p(t.p),
                "p_bonferroni": fmt_p(bonferroni(t.p, m)),
                "note": t.note,
                "paper_mean_emp": fmt(theirs.emp if theirs else None, 2),
                "paper_mean_noemp": fmt(theirs.noemp if theirs else None, 2),
                "paper_p": fmt(theirs.p if theirs else None, 3),
                "paper_p_bonferroni": fmt(theirs.p_bonferroni if theirs else None, 3),
            }
        )
    per_item = Table("table4_survey", cols, rows)

    comp = comparison_answers(ds, roles)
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
    crows: list[Row] = []
    for it in citems:
        s = summarize([comp.get(it.id, {})[p] for p in sorted(comp.get(it.id, {}))])
        crows.append(
            dict.fromkeys(ccols, "")
            | {
                "item": it.id,
                "text": it.text,
                "favours": roles.treatment if slots(it.text) else "",
                "n": str(s.n),
                "mean": fmt(s.mean, 2),
                "sd": fmt(s.sd, 2),
                "mode": fmt(s.mode, 0),
                "mode_ties": " ".join(fmt(v, 0) for v in s.mode_ties),
            }
        )
    if citems:
        pids = sorted(set.intersection(*[set(comp.get(it.id, {})) for it in citems]))
        matrix = [[comp[it.id][p] for p in pids] for it in citems]
        alpha = cronbach_alpha(matrix) if pids else cronbach_alpha([[]] * len(citems))
        # The paper reports one mean +/- sd and mode for the pair: over all answers to both.
        pooled = summarize([v for row in matrix for v in row])
        theirs = paper.COMPARISON
        crows.append(
            {
                "item": "all",
                "text": "+".join(it.id for it in citems),
                "favours": "",
                "n": str(len(pids)),
                "mean": fmt(pooled.mean, 2),
                "sd": fmt(pooled.sd, 2),
                "mode": fmt(pooled.mode, 0),
                "mode_ties": " ".join(fmt(v, 0) for v in pooled.mode_ties),
                "cronbach_alpha": fmt(alpha.alpha, 4),
                "note": alpha.note,
                "paper_alpha": fmt(theirs.alpha, 2),
                "paper_mean": fmt(theirs.mean, 1),
                "paper_sd": fmt(theirs.sd, 1),
                "paper_mode": str(theirs.mode),
            }
        )
    return per_item, Table("table4_comparison", ccols, crows)
