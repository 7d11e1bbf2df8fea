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

import tyro

from study_server.evaluation import (
    report_figures,
    report_results,
    simulation,
    simulation_page,
    survey_tables,
    tables,
)
from study_server.evaluation.load import Dataset, Participant, load_dataset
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
        t4, t4c = survey_tables.table4(ds, roles)
        eps = tables.episodes_table(ds)
        left_out = tables.excluded_episodes_table(ds)
        written += [per, t3, t3t, outc, t4, t4c, eps, left_out]
        sections += report_results.quality_md(ds, left_out)
        figs = report_figures.draw_figures(ds, roles, cfg, out / "figures")
        sections += report_results.objective_md(ds, roles, t3, t3t, per, outc)
        sections += report_results.survey_md(ds, roles, t4, t4c)
        sections += report_results.figures_md(figs, out)
    sim = None
    if Path(cfg.simulation).is_file():
        sim = simulation_page.summary_table(simulation.read_rows(cfg.simulation))
        written.append(sim)
    sections += report_results.simulation_md(sim, shown(cfg.simulation))
    for t in written:
        atomic_write_bytes(out / f"{t.name}.csv", t.csv_bytes())
    md = _dry_run_md(cfg) + _header_md(ds, cfg) + _lock_md(ds, lock) + _connections_md(conn)
    md += sections + _files_md(written)
    report = out / "report.md"
    atomic_write_bytes(report, ("\n\n".join(md).rstrip() + "\n").encode("utf-8"))
    return report, ds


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


def _connections_md(conn: tables.Table) -> list[str]:
    if not conn.rows:
        return []
    return [
        "## Connection per participant\n\nFrom each event log: episodes aborted (and replayed) "
        "by reason, page reloads, takeovers by another window and lost or closed connections "
        "(`connections.csv`).\n\n" + conn.markdown()
    ]


def _files_md(written: list[tables.Table]) -> list[str]:
    return ["## Files\n\n" + "\n".join(f"- `{t.name}.csv`" for t in written) + "\n- `figures/`"]
