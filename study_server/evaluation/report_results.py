"""The report's results sections (Markdown): data quality, the objective measures (Table 3 and
outcomes), the survey (Table 4), the figures and the simulation beside the paper's."""

from __future__ import annotations

from pathlib import Path

from study_server import paper
from study_server.evaluation import simulation_page, tables
from study_server.evaluation.load import PRACTICE, Dataset


def quality_md(ds: Dataset, left_out: tables.Table) -> list[str]:
    q = ds.protocol.quality
    rules = (
        f"The protocol's quality rules (`[quality]`) leave out an episode whose page drew fewer "
        f"than {q.min_fps:g} frames/s or whose 95th-percentile round trip was over "
        f"{q.max_rtt_p95_ms:g} ms (a rule applies only where the page measured it), and a "
        f"participant with more than {q.max_aborted_episodes} episodes aborted by their page or "
        f"more than {q.max_excluded_pct:g}% of episodes left out (listed above). Left-out "
        "episodes count in no rate; they stay in `episodes.csv` with the reason. Aborted "
        "attempts were never episodes: each was played again."
    )
    body = left_out.markdown() if left_out.rows else "None."
    return ["## Excluded episodes\n\n" + rules + "\n\n" + body]


def objective_md(ds, roles, t3, t3t, per, outc) -> list[str]:
    b, t = roles.baseline, roles.treatment
    rows = t3.by("condition")

    def ours(c: str) -> str:
        r = rows[c]
        return f"{r['mean_success_pct']} ± {r['sd_success_pct']} (n = {r['n']})"

    def theirs(c: str) -> str:
        return f"{rows[c]['paper_mean_pct']} ± {rows[c]['paper_sd_pct']}"

    head = "| | " + " | ".join(f"{c}" for c in (PRACTICE, b, t)) + " |\n|---|---|---|---|"
    ours_md = "| ours: success % (mean ± sd) | " + " | ".join(map(ours, (PRACTICE, b, t))) + " |"
    participants = paper.USER_STUDY_SUCCESS.participants
    paper_md = f"| paper ({participants} participants) | | {theirs(b)} | {theirs(t)} |"
    (tt,) = t3t.rows
    test = (
        f"Paired two-sample t-test of per-participant success % ({tt['comparison']}): "
        f"n = {tt['n']}, mean difference {tt['mean_diff_pct']} ± {tt['sd_diff_pct']} points, "
        f"t = {tt['t']}, df = {tt['df']}, p = {tt['p']}"
        + (f" ({tt['note']})" if tt["note"] else "")
        + f". Paper: p {tt['paper_p']}."
    )
    wide = per_participant_md(ds, roles, per)
    ocols = [
        "condition",
        "participants",
        "episodes",
        "success_pct_mean",
        "crash_pct_mean",
        "off_screen_pct_mean",
        "timeout_pct_mean",
        "asleep_off_pad_pct_mean",
        "crash_or_timeout_pct_mean",
        "landings",
        "mean_steps_to_land",
    ]
    oheads = [
        "condition",
        "participants",
        "episodes",
        "success %",
        "crash %",
        "off screen %",
        "timeout %",
        "asleep off pad %",
        "crash or timeout %",
        "landings",
        "mean steps to land",
    ]
    return [
        "## Objective results (paper Table 3)\n\nSuccessful landings per participant and "
        "condition, then mean ± sd over participants (`table3_success.csv`, "
        "`table3_ttest.csv`).\n\n" + "\n".join([head, ours_md, paper_md]) + "\n\n" + test,
        "### Per participant\n\nSuccess count / episodes (%) per block; `per_participant.csv` "
        "has every outcome count and the mean steps to land.\n\n" + wide,
        "### Outcomes and steps to land\n\nOutcome rates are means over participants of each "
        "participant's rate (sd in `outcomes.csv`); the original AvE code counted a timeout as a "
        "crash, *crash or timeout* gives that grouping. Steps to land: mean over all successful "
        "episodes of the condition.\n\n" + outc.markdown(ocols, oheads),
    ]


def per_participant_md(ds, roles, per) -> str:
    cells: dict[str, dict[str, str]] = {}
    for r in per.rows:
        lab = f" [{r['label']}]" if r["label"] else ""
        cells.setdefault(r["participant"], {"order": r["order"]})[r["condition"]] = (
            f"{r['success']}/{r['episodes']} ({r['success_pct']}){lab}"
        )
    conds = (PRACTICE, *roles.conditions)
    lines = ["| participant | order | " + " | ".join(conds) + " |", "|---|---|" + "---|" * 3]
    for pid in sorted(cells, key=lambda s: int(s[1:])):
        c = cells[pid]
        lines.append(f"| {pid} | {c['order']} | " + " | ".join(c.get(k, "") for k in conds) + " |")
    return "\n".join(lines)


def survey_md(ds, roles, t4, t4c) -> list[str]:
    t, b = roles.treatment, roles.baseline
    cols = [
        "text",
        f"mean_{t}",
        f"mean_{b}",
        "p",
        "p_bonferroni",
        "paper_mean_emp",
        "paper_mean_noemp",
        "paper_p",
        "paper_p_bonferroni",
    ]
    heads = ["item", t, b, "p", "p*", "paper emp", "paper no-emp", "paper p", "paper p*"]
    notes = sorted({r["note"] for r in t4.rows} - {""})
    m = len(t4.rows)
    per_item = (
        f"## Survey (paper Table 4)\n\nMean answer per copilot (1 = strongly disagree, 7 = "
        f"strongly agree; labels mapped back to conditions per participant), paired t-test p and "
        f"Bonferroni-corrected p* (x {m}); sd and t in `table4_survey.csv`.\n\n"
        + t4.markdown(cols, heads)
        + ("\n\nUndefined tests: " + "; ".join(notes) + "." if notes else "")
    )
    ccols = (
        "item text favours n mean sd mode_ties cronbach_alpha paper_alpha paper_mean paper_sd "
        "paper_mode"
    ).split()
    cheads = [
        "item",
        "wording (labels filled in per participant)",
        "high = favours",
        "n",
        "mean",
        "sd",
        "mode",
        "Cronbach's α",
        "paper α",
        "paper mean",
        "paper sd",
        "paper mode",
    ]
    cnote = [r["note"] for r in t4c.rows if r["note"]]
    comp = (
        "### Comparison items\n\nAsked once. Half the participants read each item with its two "
        "copilots swapped (counterbalanced order of mention); every answer is mapped so that a "
        "high value favours the *favours* condition, whichever label it had and whichever copilot "
        "the participant read first (an answer a on the k-point scale to an item naming the other "
        "condition first counts as k + 1 - a). Row *all*: Cronbach's α of the pair and mean ± sd "
        "/ mode over all answers to both (the paper's one row).\n\n"
        + t4c.markdown(ccols, cheads)
        + ("\n\n" + "; ".join(cnote) + "." if cnote else "")
    )
    return [per_item, comp]


def figures_md(figs: list[Path], out: Path) -> list[str]:
    captions = {
        "success_by_condition": "Success per condition, one line per participant, mean ± sd.",
        "learning_curves": "Success over episodes within each block (participants landing, %).",
        "survey": "Survey answers per item and copilot (lines join one participant's answers).",
        "trajectories": "One participant's episodes per condition: lander frames (body and legs) "
        "along the path (as the paper's Figure 3; overlapping frames = slow motion), on each "
        "episode's recorded terrain (rebuilt from its env seed for older recordings); the solid "
        "frame and x = the pose after the last step.",
    }
    lines = ["## Figures"]
    for f in figs:
        key = next((k for k in captions if f.stem.startswith(k)), f.stem)
        rel = f.relative_to(out).as_posix()
        lines.append(f"![{f.stem}]({rel})\n\n*{captions.get(key, '')}*")
    return ["\n\n".join(lines)]


def simulation_md(sim: tables.Table | None, path: Path) -> list[str]:
    if sim is None:
        return [
            f"## Simulation (paper Table 2)\n\n`{path}` not found: run `study-server "
            "simulate` to produce it; the paper's numbers are in `study_server/paper.py` "
            "(Table 2; docs/paper.md says how they were made)."
        ]
    return [
        f"## Simulation (paper Table 2)\n\nSuccess % of simulated pilots from `{path}` (mean ± sd "
        "over seeds; seeds per cell in `simulation.csv`), the paper's number in brackets.\n\n"
        + simulation_page.success_markdown(sim)
    ]
