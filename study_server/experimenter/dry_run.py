"""``study-server dry-run``: the whole pipeline, bots to report, before the first participant.

N bots (``bot.py``: the real session, game loop, copilots, fine-tuning and recorder, on an
accelerated clock) take part one after another, Laggy and Noisy pilots alternating; each is created
only after the one before has finished, so counterbalancing (finished and in-progress participants
balanced together) gives them both orders. Then ``analyze`` writes the report, marked as a dry run.

The data go to a fresh folder under ``runs/dry-run/`` (git ignores ``/runs/``) unless ``--data``
names another empty one: bots never join real participants.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from study_server.evaluation.report import AnalyzeConfig, analyze_dataset
from study_server.experimenter.bot import BotConfig, BotResult, run_bot
from study_server.experimenter.lock import check_lock
from study_server.paths import FULL_PILOT
from study_server.server.protocol import ProtocolError, load_protocol

RUNS = Path("runs") / "dry-run"
PILOTS = ("laggy", "noisy")  # alternating: the paper's two simulated pilot kinds (section 4.1)


def fresh_run_dir(parent: Path = RUNS) -> Path:
    """A new, empty folder ``parent/<UTC time>[-n]``."""
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    parent.mkdir(parents=True, exist_ok=True)
    for n in range(1, 1000):
        path = parent / (stamp if n == 1 else f"{stamp}-{n}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise SystemExit(f"error: no fresh folder could be made in {parent}")


@dataclass
class DryRunConfig:
    """Run N scripted participants (Laggy and Noisy pilots, both orders) through the real session
    in accelerated time, then `analyze` them into a report marked DRY RUN."""

    protocol: Path
    """Protocol file to run (checked on load as `serve --help` describes)."""
    bots: int = 4
    """Scripted participants, one after another (2 or more give both orders)."""
    data: Path | None = None
    """Their data folder, empty or new (default: a fresh runs/dry-run/<time>/participants)."""
    out: Path | None = None
    """The report's folder (default: report/ beside the data folder)."""
    lock: Path | None = None
    """Check the protocol and code against this pre-registration lock first, record it in every
    bot's sessions and report on it, as serve --lock and analyze --lock do."""
    full_pilot: str = str(FULL_PILOT)
    """The full pilot's checkpoint (the Laggy and Noisy pilots degrade it)."""
    seed: int = 0
    """Bot i's pilot and survey answers use seed + i."""

    def run(self) -> Path:
        report, summary = dry_run(self)
        print(summary, flush=True)
        print(report, flush=True)
        return report


def dry_run(cfg: DryRunConfig) -> tuple[Path, str]:
    """Run the bots and the analysis; returns (report.md, a one-line summary)."""
    if cfg.bots < 1:
        raise SystemExit(f"error: --bots must be at least 1, got {cfg.bots}")
    try:
        protocol = load_protocol(cfg.protocol)
    except ProtocolError as e:  # the same one line as `serve`
        raise SystemExit(f"error: {e}") from None
    lock = check_lock(cfg.lock, protocol) if cfg.lock is not None else None
    if cfg.data is None:
        data = fresh_run_dir() / "participants"
    else:
        data = cfg.data
        if data.exists() and any(data.iterdir()):
            raise SystemExit(
                f"error: --data {data} is not empty: a dry run needs a new folder (its scripted "
                "participants must never mix with real ones)"
            )
    out = cfg.out if cfg.out is not None else data.parent / "report"
    results: list[BotResult] = []
    for i in range(cfg.bots):
        bot = BotConfig(
            pilot=PILOTS[i % len(PILOTS)],
            protocol=str(cfg.protocol),
            data=str(data),
            seed=cfg.seed + i,
            full_pilot=cfg.full_pilot,
        )
        results.append(run_bot(bot, lock_sha256=lock.sha256 if lock else None))
    report, ds = analyze_dataset(
        AnalyzeConfig(out=out, data=data, lock=cfg.lock, dry_run=True, protocol_sha256=None)
    )
    orders = Counter(" -> ".join(r.order) for r in results)
    pilots = Counter(PILOTS[i % len(PILOTS)] for i in range(cfg.bots))
    seconds = sum(r.seconds for r in results)
    summary = (
        f"dry run: {cfg.bots} scripted participants ("
        + ", ".join(f"{n} {p}" for p, n in pilots.items())
        + "; orders "
        + ", ".join(f"{o} x{n}" for o, n in sorted(orders.items()))
        + f") in {seconds:.0f} s, {len(ds.included)} included, {len(ds.excluded)} excluded"
        + (f", under the lock {cfg.lock}" if lock else "")
        + f"; data in {data}"
    )
    return report, summary
