"""``study-server analyze``: every user-study result of the paper from a ``participants/`` folder
(or several: the hosts' shards of a study served from several machines, read as one).

Writes, under ``--out``: ``report.md`` (tables, figure links, exclusions, exact inputs), one CSV
per table (byte-identical on rerun over the same data: fixed formatting, sorted rows, no
timestamps) and ``figures/*.png``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from study_server import paper
from study_server.analysis import figures, simulation, tables
from study_server.analysis.load import PRACTICE, Dataset, Participant, load_dataset
from study_server.analysis.steps import episode_steps, episode_terrain
from study_server.experimenter.lock import Lock, LockError, read_lock
from study_server.paths import DATA, RESULTS, shown
from study_server.server import texts_seen
from study_server.server.storage import atomic_write_bytes, code_version
from study_server.serving.shards import HELP as DATA_HELP
from study_server.serving.shards import as_folders, check_folders


@dataclass
class AnalyzeConfig:
    """Analyse the user study: the paper's Tables 3 and 4, outcome rates, figures, report.md."""

    out: Path
    """Output folder (e.g. reports/pilot1): report.md, *.csv, figures/."""
    data: Annotated[tuple[Path, ...], tyro.conf.arg(help=DATA_HELP)] = (DATA,)
    protocol_sha256: str | None = None
    """Analyse participants of this protocol (default: the one most included participants ran)."""
    simulation: Path = RESULTS / "simulation.csv"
    """`study-server simulate` output to render beside the paper's simulation table."""
    trajectory_participant: str | None = None
    """Whose episodes the trajectory figure overlays (default: the first included)."""
    trajectory_episodes: int = 4
    """Episodes per condition in the trajectory figure (spread evenly over the block)."""
    window: int = 5
    """Moving-average window (episodes) of the learning curves."""
    skip_rrd_check: bool = False
    """Do not read every session.rrd back (faster; corrupt recordings then go unnoticed)."""
    lock: Path | None = None
    """The study's pre-registration lock (`study-server lock`): report.md says whether every
    included participant ran under it and lists those who did not (default protocol: the
    locked one)."""
    dry_run: bool = False
    """Mark report.md as a dry run of scripted participants (`study-server dry-run`)."""

    def __post_init__(self) -> None:
        self.data = as_folders(self.data)

    def run(self) -> Path:
        if len(self.data) != 1:  # none, or an ID in two shards: nothing is written
            check_folders(self.data)
        try:
            path, ds = analyze_dataset(self)
        except LockError as e:
            raise SystemExit(f"error: {e}") from None
        print(f"{len(ds.included)} included: {', '.join(p.pid for p in ds.included) or 'none'}")
        for e in ds.excluded:
            print(f"excluded {e.pid} ({e.kind}): {e.reason}")
        if self.lock is not None:
            outside = not_under_lock(ds.included, read_lock(self.lock).sha256)
            for pid, locks in outside.items():
                print(f"not under the lock {self.lock}: {pid} (sessions' locks: {locks})")
        print(f"{path}")
        return path


def analyze(cfg: AnalyzeConfig) -> Path:
    """Run the analysis; returns the path of report.md."""
    return analyze_dataset(cfg)[0]


def analyze_dataset(cfg: AnalyzeConfig) -> tuple[Path, Dataset]:
    lock = read_lock(cfg.lock) if cfg.lock is not None else None
    sha = cfg.protocol_sha256 or (lock.protocol_sha256 if lock else None)
    ds = load_dataset(cfg.data, sha, read_steps=not cfg.skip_rrd_check)
    out = Path(cfg.out)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    conn = tables.connections_table(ds)
    written: list[tables.Table] = [tables.participants_table(ds), conn]
    sections: list[str] = []
    if ds.protocol is None:
        sections.append("No participant could be included; see the exclusions above.")
    else:
        roles = tables.Roles.of(ds.protocol)
        per = tables.per_participant_table(ds, roles)
        t3, t3t = tables.table3(ds, roles)
        outc = tables.outcomes_table(ds, roles)
        t4, t4c = tables.table4(ds, roles)
        eps = tables.episodes_table(ds)
        left_out = tables.excluded_episodes_table(ds)
        written += [per, t3, t3t, outc, t4, t4c, eps, left_out]
        sections += _quality_md(ds, left_out)
        figs = _figures(ds, roles, cfg, out / "figures")
        sections += _objective_md(ds, roles, t3, t3t, per, outc)
        sections += _survey_md(ds, roles, t4, t4c)
        sections += _figures_md(figs, out)
    sim = None
    if Path(cfg.simulation).is_file():
        sim = simulation.summary_table(simulation.read_rows(cfg.simulation))
        written.append(sim)
    sections += _simulation_md(sim, shown(cfg.simulation))
    for t in written:
        atomic_write_bytes(out / f"{t.name}.csv", t.csv_bytes())
    md = _dry_run_md(cfg) + _header_md(ds, cfg) + _lock_md(ds, lock) + _connections_md(conn)
    md += sections + _files_md(written)
    report = out / "report.md"
    atomic_write_bytes(report, ("\n\n".join(md).rstrip() + "\n").encode("utf-8"))
    return report, ds


# ------------------------------------------------------------------ figures


def _names(roles: tables.Roles, ds: Dataset) -> dict[str, str]:
    return {
        PRACTICE: "practice (solo)",
        roles.treatment: roles.treatment,
        roles.baseline: roles.baseline,
    }


def _figures(ds: Dataset, roles: tables.Roles, cfg: AnalyzeConfig, fdir: Path) -> list[Path]:
    names = _names(roles, ds)
    conds = [PRACTICE, *roles.conditions]
    out = []
    rates = {
        p.pid: {c: v for c in conds if (v := tables.success_pct(p, c)) is not None}
        for p in ds.included
    }
    out.append(figures.success_by_condition(rates, conds, names, fdir / "success_by_condition.png"))
    succ = {
        c: {p.pid: [e.success for e in tables.block_episodes(p, c)] for p in ds.included}
        for c in conds
    }
    out.append(
        figures.learning_curves(succ, conds, names, fdir / "learning_curves.png", cfg.window)
    )
    proto = ds.protocol
    items = [(it.id, it.text) for it in proto.survey_per_copilot]
    comp = [(it.id, it.text) for it in proto.survey_comparison]
    out.append(
        figures.survey_answers(
            items,
            tables.survey_by_condition(ds),
            list(roles.conditions),
            names,
            comp,
            tables.comparison_answers(ds, roles),
            fdir / "survey.png",
            scale=proto.survey_per_copilot[0].scale if items else 7,
        )
    )
    who = _trajectory_participant(ds, cfg.trajectory_participant)
    if who is not None and not cfg.skip_rrd_check:
        rows = []
        for c in conds:
            eps = tables.block_episodes(who, c)
            picks = _spread(len(eps), cfg.trajectory_episodes)
            label = names[c] + (f" ({eps[0].label})" if eps and eps[0].label else "")
            rows.append((label, [episode_path(who, eps[i]) for i in picks]))
        out.append(
            figures.trajectories(
                rows,
                f"{who.pid}: episodes per condition (frames along the path; colour = time)",
                fdir / f"trajectories_{who.pid}.png",
            )
        )
    return out


def _trajectory_participant(ds: Dataset, pid: str | None) -> Participant | None:
    if not ds.included:
        return None
    if pid is None:
        return ds.included[0]
    for p in ds.included:
        if p.pid == pid:
            return p
    raise SystemExit(f"error: --trajectory-participant {pid} is not an included participant")


def _spread(n: int, k: int) -> list[int]:
    """``k`` indices spread evenly over ``range(n)``, first and last included."""
    if n <= k:
        return list(range(n))
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, k)})


def episode_path(p: Participant, ep) -> figures.Path2D:
    """One recorded episode as a drawable path (legs, final pose) on its recorded terrain.

    Recordings made before terrain and poses were recorded get the terrain rebuilt from the env
    seed (``steps.episode_terrain``; none when its pad disagrees) and a body-only path.
    """
    st = episode_steps(p.rrd_for(ep.key), ep.key)
    terrain, _ = episode_terrain(st, ep.seed)
    title = f"ep {ep.episode}: {ep.outcome} ({ep.steps} steps)"
    return figures.path_from_steps(title, ep.outcome, st, terrain)


# ------------------------------------------------------------------ markdown

DRY_RUN_BANNER = "DRY RUN: scripted participants, not data."


def _dry_run_md(cfg: AnalyzeConfig) -> list[str]:
    if not cfg.dry_run:
        return []
    return [
        f"{DRY_RUN_BANNER} Every participant below is a bot run by `study-server dry-run` to "
        "check the pipeline before the first real participant; no number here is a result."
    ]


def not_under_lock(included: list[Participant], lock_sha256: str) -> dict[str, str]:
    """Participants with a session that did not run under the lock: pid -> their sessions'
    locks, in order (``none``: a session under no lock)."""
    out = {}
    for p in included:
        locks = p.session_locks
        if not locks or any(h != lock_sha256 for h in locks):
            out[p.pid] = ", ".join(f"`{h}`" if h else "none" for h in locks) or "no session"
    return out


def _lock_md(ds: Dataset, lock: Lock | None) -> list[str]:
    if lock is None:
        return []
    lines = [
        f"- Lock `{lock.path}` sha256 `{lock.sha256}` (created {lock.data.get('created')}).",
        f"- Pre-registered analysis: `{lock.analysis}`.",
    ]
    if ds.protocol is not None:
        same = ds.protocol.sha256 == lock.protocol_sha256
        lines.append(
            f"- Locked protocol sha256 `{lock.protocol_sha256}`: "
            + ("the analysed protocol." if same else f"NOT the analysed `{ds.protocol.sha256}`.")
        )
    now = code_version()
    lines.append(
        f"- Analysis code version `{now}`"
        + (
            " is the locked one."
            if now == lock.code_version
            else f", the lock's `{lock.code_version}`."
        )
    )
    outside = not_under_lock(ds.included, lock.sha256)
    n = len(ds.included)
    if not outside:
        verdict = f"All {n} included participants ran every session under the lock."
    else:
        verdict = (
            f"{len(outside)} of {n} included participants did not run every session under the "
            "lock (each session records the lock it was served under in its `session_open` "
            "event):\n\n| participant | sessions' locks |\n|---|---|"
            + "".join(f"\n| {pid} | {locks} |" for pid, locks in outside.items())
        )
    return ["## Pre-registration lock\n\n" + "\n".join(lines) + "\n\n" + verdict]


def texts_md(records: list) -> list[str]:
    """The report's lines on the texts the participants read (sha256 kept in their records):
    one per version set, then one per text that differs (edited mid-study)."""
    groups: dict[str, list[str]] = {}
    for r in records:
        groups.setdefault(texts_seen.short(r.texts_sha256), []).append(r.id)
    lines = [f"- Texts read (sha256) `{k}`: {', '.join(v)}." for k, v in sorted(groups.items())]
    return lines + [f"- **Note**: {line}." for line in texts_seen.changes(records)]


def _header_md(ds: Dataset, cfg: AnalyzeConfig) -> list[str]:
    proto = ds.protocol
    lines = [
        "# User study report" + (f": protocol `{proto.name}`" if proto else ""),
        "Generated by `study-server analyze` from the recordings on disk (the paper: Du et al. "
        "2020, *AvE: Assistance via Empowerment*, user study, Tables 3 and 4).",
    ]
    found = len(ds.included) + len(ds.excluded)
    inputs = [
        "## Inputs",
        f"- Data folder{'s' if len(cfg.data) > 1 else ''}: "
        + ", ".join(f"`{shown(d)}`" for d in as_folders(cfg.data))
        + f" ({found} participant folders; "
        f"{len(ds.included)} included, {len(ds.excluded)} excluded).",
        "- Included: " + (", ".join(p.pid for p in ds.included) or "none") + ".",
    ]
    screened = sum(e.kind == "screened_out" for e in ds.excluded)
    if screened or (proto is not None and proto.device is not None):
        inputs.append(
            f"- Screened out by the device check before consent: {screened} (never participants "
            "of the study: no episode, no survey; listed under the excluded)."
        )
    if proto is not None:
        inputs.append(f"- Protocol: `{proto.name}` sha256 `{proto.sha256}`.")
        versions: dict[str, list[str]] = {}
        for p in ds.included:
            for v in p.session_code_versions:
                versions.setdefault(v, []).append(p.pid)
        for v, pids in sorted(versions.items()):
            inputs.append(f"- Sessions' code version `{v}`: {', '.join(pids)}.")
        inputs.extend(texts_md([p.record for p in ds.included]))
        roles = tables.Roles.of(proto)
        inputs.append(
            f"- Conditions: `{roles.treatment}` (c_emp = "
            f"{proto.conditions[roles.treatment].c_emp:g}) is the paper's *Emp*, "
            f"`{roles.baseline}` (c_emp = {proto.conditions[roles.baseline].c_emp:g}) its "
            "*No-Emp*; "
            "participants saw neutral labels, mapped back per participant from participant.json."
        )
        for cond in roles.conditions:
            # Episode 1 of a block runs the protocol's pretrained checkpoint (later ones the
            # participant's fine-tuned copies), so this names the copilot each block started from.
            starts = sorted(
                {
                    e.copilot_sha256 or "?"
                    for p in ds.included
                    for e in p.episodes
                    if e.condition == cond and e.episode == 1
                }
            )
            inputs.append(
                f"- `{cond}` copilot at block start (checkpoint sha256): "
                + ", ".join(f"`{s}`" for s in starts)
                + "."
            )
    inputs.append(f"- Analysis code version `{code_version()}`.")
    inputs.append(
        "- Per participant (order, labels, protocol and recording sha256): `participants.csv`."
    )
    lines.append("\n".join(inputs))
    excl = ["## Excluded participants"]
    if ds.excluded:
        excl.append("| participant | kind | reason |\n|---|---|---|")
        excl[-1] += "".join(
            f"\n| {e.pid} | {e.kind} | {e.reason.replace('|', '/')} |" for e in ds.excluded
        )
    else:
        excl.append("None.")
    if ds.warnings:
        excl.append("Warnings (data kept):\n" + "\n".join(f"- {w}" for w in ds.warnings))
    lines.append("\n\n".join(excl))
    return lines


def _quality_md(ds: Dataset, left_out: tables.Table) -> list[str]:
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


def _connections_md(conn: tables.Table) -> list[str]:
    if not conn.rows:
        return []
    return [
        "## Connection per participant\n\nFrom each event log: episodes aborted (and replayed) "
        "by reason, page reloads, takeovers by another window and lost or closed connections "
        "(`connections.csv`).\n\n" + conn.markdown()
    ]


def _objective_md(ds, roles, t3, t3t, per, outc) -> list[str]:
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
    wide = _per_participant_md(ds, roles, per)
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


def _per_participant_md(ds, roles, per) -> str:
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


def _survey_md(ds, roles, t4, t4c) -> list[str]:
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


def _figures_md(figs: list[Path], out: Path) -> list[str]:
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


def _simulation_md(sim: tables.Table | None, path: Path) -> list[str]:
    if sim is None:
        return [
            f"## Simulation (paper Table 2)\n\n`{path}` not found: run `study-server "
            "simulate` to produce it; the paper's numbers are in `study_server/paper.py` "
            "(Table 2; docs/paper.md says how they were made)."
        ]
    return [
        f"## Simulation (paper Table 2)\n\nSuccess % of simulated pilots from `{path}` (mean ± sd "
        "over seeds; seeds per cell in `simulation.csv`), the paper's number in brackets.\n\n"
        + simulation.success_markdown(sim)
    ]


def _files_md(written: list[tables.Table]) -> list[str]:
    return ["## Files\n\n" + "\n".join(f"- `{t.name}.csv`" for t in written) + "\n- `figures/`"]
