"""``study-server bot``: a scripted participant that runs a whole protocol headless.

The bot is created like a real participant (``ParticipantStore.create``, as ``participant new``
does: balanced order, seeds, token), gets its ``Session`` from a ``SessionRegistry`` by token as
the web app does, and then uses only what the browser uses: ``accept_consent``,
``finish_instructions``, ``break_shown`` at each break (as the page reports it on screen),
``press_start`` once the view says ``can_start``, keys through the ``set_keys`` path
(``PilotKeys``: the scripted pilot's action -> key mask), survey answers (seeded random Likert
values), which end it. So a bot run exercises the real
session, game loop, copilot, fine-tuning and recorder, and leaves the same files a person would.

By default the clock is accelerated (no sleeping: a smoke protocol takes seconds); ``--realtime``
plays at 50 Hz like a person.

A bot killed mid-run leaves its participant unfinished; run again, it goes on with that
participant (``--resume``, the default), as a person reopening their link would: the same
session resumed from disk, the episode cut off replayed. Its own participants are those whose
``created`` event says ``created_by`` this bot command with the same pilot and seed (and the same
protocol); one being driven by another bot (its lock is held) or away past the protocol's limits
(``idle.py``) is not taken. ``--no-resume`` always creates a new participant.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from study_server.copilot.full_pilot import make_pilot
from study_server.event_log import Kind
from study_server.paths import DATA, FULL_PILOT, SMOKE_PROTOCOL
from study_server.server.game_loop import AcceleratedClock, PilotKeys, RealClock
from study_server.server.participant_folder import (
    ParticipantAbandoned,
    ParticipantBusy,
    ParticipantWithdrawn,
)
from study_server.server.protocol import Protocol, ProtocolError, load_protocol
from study_server.server.registry import SessionRegistry
from study_server.server.session import Phase, Session
from study_server.server.storage import NOT_IN_PROGRESS, ParticipantStore
from study_server.writes import WriteFailed

log = logging.getLogger(__name__)


@dataclass
class BotResult:
    """What a bot run did: the participant and every episode's (block, label, outcome)."""

    participant_id: str
    order: tuple[str, ...]
    labels: dict[str, str]
    outcomes: list[tuple[int, str | None, str]]
    seconds: float
    pdir: Path
    resumed: bool = False  # went on with this bot's unfinished participant (``--resume``)

    def summary(self) -> str:
        resumed = " (resumed)" if self.resumed else ""
        lines = [
            f"participant {self.participant_id}{resumed}: order {' -> '.join(self.order)} "
            f"({', '.join(f'{c} = {lab}' for c, lab in self.labels.items())}), "
            f"{len(self.outcomes)} episodes in {self.seconds:.1f} s, data in {self.pdir}"
        ]
        by_label = {lab: c for c, lab in self.labels.items()}
        blocks = sorted({b for b, _, _ in self.outcomes})
        for b in blocks:
            rows = [(lab, o) for bb, lab, o in self.outcomes if bb == b]
            label = rows[0][0]
            name = "practice (solo)" if label is None else f"block {b}: copilot {label} "
            name += "" if label is None else f"({by_label[label]})"
            counts = Counter(o for _, o in rows)
            n_ok = counts.get("success", 0)
            detail = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
            lines.append(f"  {name:<28} {n_ok}/{len(rows)} landed   [{detail}]")
        return "\n".join(lines)


def survey_answers(items, rng: np.random.Generator) -> dict[str, int]:
    """Scripted Likert answers: uniform over each item's scale, from the bot's seeded RNG."""
    return {it.id: int(rng.integers(1, it.scale + 1)) for it in items}


def drive(
    session: Session,
    rng: np.random.Generator,
    timeout_s: float = 600.0,
    stop: threading.Event | None = None,
) -> None:
    """Take ``session`` from wherever it is to DONE (or until ``stop``) through the browser's
    calls only."""
    changed = threading.Condition()
    generation = [0]

    def on_event(kind: str, payload: object) -> None:
        if kind == "view":
            with changed:
                generation[0] += 1
                changed.notify_all()

    unsubscribe = session.add_listener(on_event)
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            with changed:
                seen = generation[0]
            v = session.view()
            acted = False
            if v.phase == Phase.DEVICE_CHECK:  # no page to measure: recorded as a bot's pass
                acted = session.device_checked({"passed": True, "reasons": [], "by": "bot"})
            elif v.phase == Phase.CONSENT:
                acted = session.accept_consent()
            elif v.phase == Phase.INSTRUCTIONS:
                acted = session.finish_instructions()
            elif v.phase == Phase.BREAK and not v.break_shown:
                acted = session.break_shown(v.break_id)  # as a page does once it is drawn
            elif v.phase == Phase.BREAK and v.can_start:
                acted = session.press_start()
            elif v.phase == Phase.SURVEY:
                acted = session.submit_survey(survey_answers(v.survey, rng))
            elif v.phase == Phase.DONE:
                return
            if stop is not None and stop.is_set():
                return
            if session.error is not None:
                raise RuntimeError(f"{session.participant_id}: session failed") from session.error
            if time.monotonic() > deadline:
                raise TimeoutError(f"{session.participant_id}: stuck in {v.phase} ({v.message!r})")
            if not acted:  # wait for the next view (the backstop timeout covers a lost race)
                with changed:
                    changed.wait_for(lambda s=seen: generation[0] != s, timeout=0.5)
    finally:
        unsubscribe()


@dataclass
class BotConfig:
    """Run one scripted participant through a whole protocol (headless, same Session API)."""

    pilot: Literal["laggy", "noisy", "full", "noop", "sensor"]
    """The simulated pilot whose actions become key presses."""
    protocol: str = str(SMOKE_PROTOCOL)
    """Protocol file to run."""
    data: str = str(DATA)
    """Participant data folder (the bot is created there like any participant)."""
    realtime: bool = False
    """Play at 50 Hz on the wall clock (default: accelerated clock, no sleeping)."""
    seed: int = 0
    """Seed of the pilot's and the survey answers' randomness."""
    full_pilot: str = str(FULL_PILOT)
    """The full pilot's checkpoint (laggy, noisy and full degrade or are it)."""
    timeout_s: float = 600.0
    """Give up when the session makes no progress to DONE within this many seconds."""
    resume: bool = True
    """Go on with this bot's unfinished participant (same protocol, pilot and seed) if a killed
    run left one; --no-resume always creates a new participant."""

    def run(self) -> BotResult:
        try:
            result = run_bot(self)
        except ProtocolError as e:  # the same one line as `participant new`
            raise SystemExit(f"error: {e}") from None
        except RuntimeError as e:
            if isinstance(e.__cause__, WriteFailed):  # the disk refused: one line, no trace
                raise SystemExit(f"error: {e}: the study cannot record: {e.__cause__}") from None
            raise
        print(result.summary(), flush=True)
        return result


def run_bot(cfg: BotConfig, *, lock_sha256: str | None = None) -> BotResult:
    """Create one participant and drive their session to DONE; ``lock_sha256``: the lock the
    protocol was checked against (``lock.check_lock``), recorded as ``serve --lock`` does."""
    t0 = time.perf_counter()
    protocol = load_protocol(cfg.protocol)
    store = ParticipantStore(cfg.data)
    registry = SessionRegistry(
        store,
        protocol,
        clock_factory=RealClock if cfg.realtime else AcceleratedClock,
        lock_sha256=lock_sha256,
    )
    keys = PilotKeys(make_pilot(cfg.pilot, cfg.full_pilot, cfg.seed))
    mark = {"command": "bot", "pilot": cfg.pilot, "seed": cfg.seed}
    try:
        session = _resume(store, registry, protocol, mark, keys) if cfg.resume else None
        resumed = session is not None
        if session is None:
            _, token = store.create(protocol, created_by=mark)
            session = registry.get(token, keys=keys)
        assert session is not None  # resumed, or the token was just created
        record = session.record
        drive(session, np.random.default_rng(cfg.seed), cfg.timeout_s)
        outcomes = session.outcomes()
    finally:
        registry.close_all()  # waits for the last fine-tune and the session.rrd rebuild
    return BotResult(
        participant_id=record.id,
        order=record.order,
        labels=record.labels,
        outcomes=outcomes,
        seconds=time.perf_counter() - t0,
        pdir=store.dir(record.id),
        resumed=resumed,
    )


def _resume(
    store: ParticipantStore,
    registry: SessionRegistry,
    protocol: Protocol,
    mark: dict,
    keys: PilotKeys,
) -> Session | None:
    """The session of the oldest unfinished participant this bot (``mark``) created under
    ``protocol`` that no one else drives and that is not away past its limits; None if none."""
    for record in store.list():
        if record.protocol_sha256 != protocol.sha256:
            continue
        events = store.events(record.id)
        created = next((e for e in events if e.get("type") == Kind.CREATED), {})
        if created.get("created_by") != mark:
            continue
        if store.assignment_status(record.id, protocol) in NOT_IN_PROGRESS:
            continue
        try:
            return registry.session_for(record, keys=keys)
        except (ParticipantBusy, ParticipantWithdrawn, ParticipantAbandoned) as e:
            log.info("not resuming %s: %s", record.id, e)
    return None


if __name__ == "__main__":  # `python -m study_server.experimenter.bot` = `study-server bot`
    import tyro

    tyro.cli(BotConfig).run()
