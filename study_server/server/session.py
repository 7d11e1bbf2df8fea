"""One participant's session: an explicit state machine over the study, and its worker thread.

Phases and the events that move between them (``TRANSITIONS`` is the whole table; any other
(phase, event) pair is refused: the call returns False and nothing changes)::

    CONSENT --accept_consent--> INSTRUCTIONS --finish_instructions--> BREAK
    BREAK --press_start (only when can_start)--> PLAYING
    PLAYING --episode_end--> BREAK             (more episodes to play)
    PLAYING --last_episode_end--> SURVEY       (the last episode of the last block)
    SURVEY --submit_survey--> DEBRIEF --finish_debrief--> DONE
    any phase but PLAYING --withdraw--> WITHDRAWN   (terminal)

``withdraw`` is not called by the page: the session fires it itself when the experimenter's
``withdrawn.json`` appears (``storage.ParticipantStore.withdraw``), at its next event, after the
episode being played, or within a second while idle; it then closes its recorder and releases
the participant's ``.session.lock``.

The episodes form one plan: the practice block (solo, the human's action is executed), then one
block per condition in the participant's order, each with this participant's own copy of that
condition's copilot, loaded from the protocol's checkpoint and shown under its neutral label.
Between two episodes the phase is BREAK: the last outcome is shown, the copilot that just played
is fine-tuned on this participant's transitions (``training=True``), a minimum pause passes, and
only then ``can_start``; the next episode starts on ``press_start`` only, never on a timer.

Threads: the web layer calls the public methods from viser's thread pool; one worker thread per
session runs everything slow (episodes through ``game_loop.run_episode``, fine-tuning, loading
copilots, preparing the next episode), so every public call returns at once. State is guarded by
one re-entrant lock; view events are emitted under it so listeners see them in order. Frames are
emitted from the worker without the lock (listeners must only copy and return).

Resume: a Session built on a participant folder with events reads ``events.jsonl`` to find where
the participant was; an episode that started and never ended (the server died) gets an
``episode_aborted`` event and is played again with the same number and seed, attempt + 1.
The copilot of each condition comes back from its latest fine-tuned checkpoint (sha256 checked
against the ``finetune`` event), its replay buffer from the saved ``transitions/*.npz`` and the
rest of its training (target, Adam, update count, sampler RNG) from the learner state saved with
that checkpoint, so its training goes on exactly as without the crash; a fine-tune that the crash
cut off is run again before the next start.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path

import numpy as np

from study_server.lander.empowerment import EmpowermentBonus
from study_server.lander.empowerment import EmpowermentConfig as EmpRollouts
from study_server.lander.env import PAD_Y, AveLunarLander
from study_server.server.game_loop import (
    Clock,
    EpisodeResult,
    EpisodeSetup,
    Frame,
    KeySource,
    LatestKeys,
    RealClock,
    copilot_transitions,
    make_frame,
    read_pose,
    run_episode,
)
from study_server.server.paths import inside
from study_server.server.protocol import ConditionSpec, Protocol, SurveyItem
from study_server.server.recorder import Recorder, read_events
from study_server.server.storage import (
    ParticipantRecord,
    ParticipantWithdrawn,
    SessionLock,
    atomic_write_json,
    read_withdrawal,
)

log = logging.getLogger(__name__)

_WITHDRAWAL_POLL_S = 1.0  # an idle session looks for withdrawn.json this often

__all__ = [
    "TRANSITIONS",
    "WITHDRAWN_TEXT",
    "Event",
    "Frame",
    "Phase",
    "Session",
    "SessionView",
    "Slot",
    "SurveyError",
    "Terrain",
    "episode_plan",
]


class Phase(StrEnum):
    CONSENT = "consent"
    INSTRUCTIONS = "instructions"
    BREAK = "break"  # between episodes (also before the first one of each block)
    PLAYING = "playing"
    SURVEY = "survey"
    DEBRIEF = "debrief"
    DONE = "done"
    WITHDRAWN = "withdrawn"  # the experimenter withdrew the participant (storage: withdraw)


class Event(StrEnum):
    ACCEPT_CONSENT = "accept_consent"
    FINISH_INSTRUCTIONS = "finish_instructions"
    PRESS_START = "press_start"
    EPISODE_END = "episode_end"
    LAST_EPISODE_END = "last_episode_end"
    SUBMIT_SURVEY = "submit_survey"
    FINISH_DEBRIEF = "finish_debrief"
    WITHDRAW = "withdraw"


TRANSITIONS: dict[tuple[Phase, Event], Phase] = {
    (Phase.CONSENT, Event.ACCEPT_CONSENT): Phase.INSTRUCTIONS,
    (Phase.INSTRUCTIONS, Event.FINISH_INSTRUCTIONS): Phase.BREAK,
    (Phase.BREAK, Event.PRESS_START): Phase.PLAYING,
    (Phase.PLAYING, Event.EPISODE_END): Phase.BREAK,
    (Phase.PLAYING, Event.LAST_EPISODE_END): Phase.SURVEY,
    (Phase.SURVEY, Event.SUBMIT_SURVEY): Phase.DEBRIEF,
    (Phase.DEBRIEF, Event.FINISH_DEBRIEF): Phase.DONE,
    # From anywhere but mid-episode (the episode ends first, so its data stays whole); from DONE
    # too: a participant may withdraw after finishing.
    **{
        (phase, Event.WITHDRAW): Phase.WITHDRAWN
        for phase in Phase
        if phase not in (Phase.PLAYING, Phase.WITHDRAWN)
    },
}

WITHDRAWN_TEXT = "**This session has ended.** Thank you for your time; you may close this page."

OUTCOME_TEXT = {
    "success": "Landed between the flags!",
    "crash": "Crashed.",
    "off_screen": "Flew off the screen.",
    "timeout": "Out of time.",
    "asleep_off_pad": "Came to rest outside the flags.",
}


class SurveyError(ValueError):
    """Survey answers are incomplete or invalid; ``missing`` / ``invalid`` name the items."""

    def __init__(self, missing: list[str], invalid: list[str]):
        self.missing, self.invalid = missing, invalid
        parts = []
        if missing:
            parts.append(f"missing answers: {', '.join(missing)}")
        if invalid:
            parts.append(f"invalid answers: {', '.join(invalid)}")
        super().__init__("; ".join(parts))


def write_survey(
    pdir: Path,
    protocol: Protocol,
    record: ParticipantRecord,
    answers: dict[str, int],
    items: tuple[SurveyItem, ...],
) -> None:
    """Write ``survey.json`` atomically: the answers with every item's text, label and condition
    (so the file is readable without the protocol; docs/data-format.md)."""
    by_label = {label: cond for cond, label in record.labels.items()}
    atomic_write_json(
        pdir / "survey.json",
        {
            "participant": record.id,
            "protocol_sha256": protocol.sha256,
            "submitted": datetime.now(UTC).isoformat(timespec="seconds"),
            "labels": record.labels,
            "answers": answers,
            "items": [
                {
                    "id": it.id,
                    "text": it.text,
                    "scale": it.scale,
                    "about": it.about,
                    "condition": by_label.get(it.about) if it.about else None,
                }
                for it in items
            ],
        },
    )


@dataclass(frozen=True)
class SessionView:
    """Everything the page shows; condition names never appear here (only neutral labels)."""

    participant_id: str
    phase: Phase
    block_index: int | None  # 0 = practice, 1, 2 = copilot blocks
    block_title: str | None
    copilot_label: str | None  # None = solo
    episode: int  # 1-based within the block: the next one (BREAK) or the current one (PLAYING)
    episodes_in_block: int
    last_outcome: str | None
    training: bool
    can_start: bool
    message: str
    survey: tuple[SurveyItem, ...] = ()


@dataclass(frozen=True)
class Terrain:
    """Ground polyline (m), the two flags' x (m) and the pad height (m) of one episode."""

    episode_key: str
    polyline: tuple[tuple[float, float], ...]
    flag_x: tuple[float, float]
    pad_y: float


@dataclass(frozen=True)
class Slot:
    """One episode of the plan (any number of attempts share it)."""

    index: int  # position in the plan
    block: int  # 0 practice, 1.. copilot blocks
    episode: int  # 1-based within the block
    episodes: int
    max_steps: int
    condition: str | None  # None = practice (solo)
    label: str | None

    def key(self, attempt: int) -> str:
        return f"b{self.block}e{self.episode:02d}a{attempt}"


def episode_plan(protocol: Protocol, record: ParticipantRecord) -> tuple[Slot, ...]:
    """Practice, then one block per condition in the participant's order."""
    slots: list[Slot] = []
    blocks = [(protocol.practice, None)] + [(protocol.condition_block, c) for c in record.order]
    for b, (spec, cond) in enumerate(blocks):
        label = record.labels[cond] if cond is not None else None
        for e in range(1, spec.episodes + 1):
            slots.append(Slot(len(slots), b, e, spec.episodes, spec.max_steps, cond, label))
    return tuple(slots)


def derive_seed(base: int, *key: int) -> int:
    """An independent 32-bit seed for ``key`` (e.g. block, episode) from a participant seed."""
    return int(np.random.SeedSequence(entropy=base, spawn_key=key).generate_state(1)[0])


@dataclass
class _CopilotState:
    """What the session knows about one condition's copilot (restored from disk or live)."""

    checkpoint: Path  # where it loads from (protocol's, or the latest fine-tuned one)
    expected_sha256: str | None = None
    feed_keys: list[str] = field(default_factory=list)  # episodes whose transitions to replay
    learner: Path | None = None  # training state of the latest fine-tune (None: fresh Adam)
    learner_sha256: str | None = None
    copilot: object | None = None  # agent.Copilot once loaded


@dataclass
class _Prepared:
    slot: Slot
    attempt: int
    env: AveLunarLander
    obs: np.ndarray
    terrain: Terrain


@dataclass
class _PendingFinetune:
    condition: str
    episode_key: str
    steps: int


class Session:
    """One participant, from consent to done. See the module docstring."""

    def __init__(
        self,
        pdir: str | Path,
        record: ParticipantRecord,
        protocol: Protocol,
        *,
        clock: Clock | None = None,
        keys: KeySource | None = None,
    ):
        self.participant_id = record.id
        self.pdir = Path(pdir)
        self.record = record
        self.protocol = protocol
        self.clock: Clock = clock or RealClock()
        self.keys: KeySource = keys or LatestKeys()
        self.plan = episode_plan(protocol, record)
        self.survey_items = protocol.survey_items(record.labels)
        self.error: BaseException | None = None  # set when the worker failed (see _work)

        self._lock = threading.RLock()
        self._listeners: list[Callable[[str, object], None]] = []
        self._stop = threading.Event()
        self._jobs: queue.Queue = queue.Queue()
        self._phase = Phase.CONSENT
        self._pos = 0  # plan index of the next (BREAK) or current (PLAYING) episode
        self._attempt = 1
        self._last_outcome: str | None = None
        self._training = False
        self._ready = False  # BREAK: next episode prepared, fine-tune done, pause elapsed
        self._pause_until = 0.0
        self._prepared: _Prepared | None = None
        self._terrain: Terrain | None = None
        self._outcomes: list[tuple[int, str | None, str]] = []  # (block, label, outcome)
        self._copilots: dict[str, _CopilotState] = {
            name: _CopilotState(spec.checkpoint) for name, spec in protocol.conditions.items()
        }
        self.loop_stats: list[EpisodeResult] = []  # last episodes' timing (bench reads it)
        self._closed = False

        marker = read_withdrawal(self.pdir)
        if marker is not None and marker.get("data_deleted"):
            raise ParticipantWithdrawn(f"{record.id} withdrew and their data was deleted")
        self._session_lock = SessionLock(self.pdir)  # one live session per participant
        events = read_events(self.pdir)  # before the recorder appends anything
        try:
            self.recorder = Recorder(self.pdir, record, protocol)
        except BaseException:
            self._session_lock.release()
            raise
        pending = self._restore(events)
        self._worker = threading.Thread(target=self._work, name=f"session-{record.id}", daemon=True)
        self._worker.start()
        if self._withdraw_if_marked():
            return
        if self._phase == Phase.BREAK:
            self._begin_break(pending)
        elif pending is not None:  # died after the last episode, before its fine-tune
            self._submit(lambda: self._finetune(pending))

    # ------------------------------------------------------------ public API (any thread)

    def view(self) -> SessionView:
        with self._lock:
            return self._view_locked()

    def terrain(self) -> Terrain | None:
        """The terrain of the current or next episode (None outside the game phases)."""
        return self._terrain

    def outcomes(self) -> list[tuple[int, str | None, str]]:
        """(block, label, outcome) of every episode completed so far, in order."""
        with self._lock:
            return list(self._outcomes)

    def accept_consent(self) -> bool:
        return self._fire(Event.ACCEPT_CONSENT)

    def finish_instructions(self) -> bool:
        with self._lock:
            if not self._fire(Event.FINISH_INSTRUCTIONS):
                return False
            self._begin_break(None)
            return True

    def set_keys(self, mask: int, seq: int, client_ms: float) -> None:
        """The browser's held-key mask; trivial and thread-safe (one atomic tuple store)."""
        setter = getattr(self.keys, "set", None)
        if setter is not None:
            setter(mask, seq, client_ms)

    def press_start(self) -> bool:
        """BREAK -> PLAYING when ``can_start``; otherwise ignored (returns False)."""
        with self._lock:
            if self._phase != Phase.BREAK or not self._ready or self._training:
                log.debug("%s: press_start ignored in %s", self.participant_id, self._phase)
                return False
            self._ready = False
            self._fire(Event.PRESS_START)
            self._submit(self._play)
            return True

    def submit_survey(self, answers: dict[str, int]) -> bool:
        """SURVEY -> DEBRIEF with every item answered; raises SurveyError naming what is wrong."""
        with self._lock:
            if self._phase != Phase.SURVEY:
                log.debug("%s: survey ignored in %s", self.participant_id, self._phase)
                return False
            ids = {it.id for it in self.survey_items}
            missing = [it.id for it in self.survey_items if it.id not in answers]
            invalid = [k for k in answers if k not in ids]
            for it in self.survey_items:
                v = answers.get(it.id)
                ok = isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= it.scale
                if it.id in answers and not ok:
                    invalid.append(f"{it.id}={v!r} (must be 1..{it.scale})")
            if missing or invalid:
                raise SurveyError(missing, invalid)
            clean = {it.id: int(answers[it.id]) for it in self.survey_items}
            write_survey(self.pdir, self.protocol, self.record, clean, self.survey_items)
            self.recorder.event("survey", answers=clean)
            return self._fire(Event.SUBMIT_SURVEY)

    def finish_debrief(self) -> bool:
        return self._fire(Event.FINISH_DEBRIEF)

    def add_listener(self, fn: Callable[[str, object], None]) -> Callable[[], None]:
        """Subscribe to ("view", SessionView), ("frame", Frame), ("terrain", Terrain)."""
        with self._lock:
            self._listeners.append(fn)

        def unsubscribe() -> None:
            with self._lock:
                if fn in self._listeners:
                    self._listeners.remove(fn)

        return unsubscribe

    def close(self, timeout: float = 30.0) -> None:
        """Stop the worker (an episode in progress is recorded as aborted), flush the recorder."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        self._jobs.put((None, None))
        self._worker.join(timeout)
        if self._worker.is_alive():
            log.warning("%s: worker still busy after %.0f s", self.participant_id, timeout)
        self.recorder.close()
        self._session_lock.release()

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until the worker has no job queued or running (tests and bots)."""
        done = threading.Event()
        self._jobs.put(("signal", done.set))
        return done.wait(timeout)

    # ------------------------------------------------------------ state machine

    def _fire(self, event: Event, by: str | None = None) -> bool:
        with self._lock:
            if event != Event.WITHDRAW and self._withdraw_if_marked():
                return False
            target = TRANSITIONS.get((self._phase, event))
            if target is None:
                log.debug("%s: %s refused in %s", self.participant_id, event, self._phase)
                return False
            self._enter(target, by or event.value)
            return True

    def _enter(self, phase: Phase, by: str) -> None:
        # Called with the lock held. The phase event is fsynced before anyone sees the new view.
        prev, self._phase = self._phase, phase
        self.recorder.event("phase", phase=phase.value, prev=prev.value, by=by)
        if phase not in (Phase.BREAK, Phase.PLAYING):
            self._terrain = None
        self._emit_view()

    def _withdraw_if_marked(self) -> bool:
        """If the experimenter withdrew the participant, end the session now; True if ended."""
        with self._lock:
            if self._phase == Phase.WITHDRAWN:
                return True
            if (self._phase, Event.WITHDRAW) not in TRANSITIONS:
                return False  # mid-episode: checked again when it ends
            marker = read_withdrawal(self.pdir)
            if marker is None:
                return False
            self.recorder.event("withdrawn", reason=marker.get("reason", ""), by="experimenter")
            self._ready, self._training = False, False
            self._fire(Event.WITHDRAW)
            # Nothing more will be recorded: let go of the participant now (a deletion waits for
            # it), after any job already queued.
            self._submit(self._release)
            return True

    def _release(self) -> None:
        self.recorder.close()
        self._session_lock.release()

    def _slot(self) -> Slot | None:
        return self.plan[self._pos] if self._pos < len(self.plan) else None

    def _view_locked(self) -> SessionView:
        phase = self._phase
        slot = self._slot() if phase in (Phase.BREAK, Phase.PLAYING) else None
        training = self._training and phase == Phase.BREAK
        can_start = phase == Phase.BREAK and self._ready and not self._training
        return SessionView(
            participant_id=self.participant_id,
            phase=phase,
            block_index=slot.block if slot else None,
            block_title=self._block_title(slot) if slot else None,
            copilot_label=slot.label if slot else None,
            episode=slot.episode if slot else 0,
            episodes_in_block=slot.episodes if slot else 0,
            last_outcome=self._last_outcome,
            training=training,
            can_start=can_start,
            message=self._message(phase, slot, training, can_start),
            survey=self.survey_items if phase == Phase.SURVEY else (),
        )

    def _block_title(self, slot: Slot) -> str:
        if slot.condition is None:
            return "Practice"
        return f"Block {slot.block} of {len(self.record.order)}"

    def _message(self, phase: Phase, slot: Slot | None, training: bool, can_start: bool) -> str:
        texts = self.protocol.texts
        if phase == Phase.CONSENT:
            return texts.get("consent", "")
        if phase == Phase.INSTRUCTIONS:
            return texts.get("instructions", "")
        if phase == Phase.DEBRIEF:
            return texts.get("debrief", "")
        if phase == Phase.SURVEY:
            return "Please answer every question (1 = strongly disagree, 7 = strongly agree)."
        if phase == Phase.DONE:
            return "**Thank you!** The session is complete; you may close this page."
        if phase == Phase.WITHDRAWN:
            return WITHDRAWN_TEXT
        if slot is None:
            return ""
        who = "alone" if slot.label is None else f"with copilot **{slot.label}**"
        head = f"**{self._block_title(slot)}** ({who}): episode {slot.episode} of {slot.episodes}"
        if phase == Phase.PLAYING:
            return head + "\n\nUp: main engine, Left / Right: side engines."
        lines = []
        if self._last_outcome is not None:
            lines.append(f"Last episode: {OUTCOME_TEXT.get(self._last_outcome, '')}")
        if slot.episode == 1 and slot.label is not None:
            lines.append(f"A new block starts: you now fly with copilot **{slot.label}**.")
        lines.append(head)
        if training:
            lines.append("The copilot is learning from your last episode, one moment ...")
        elif can_start:
            lines.append("Press **Start** when you are ready.")
        else:
            lines.append("Take a short break ...")
        return "\n\n".join(lines)

    # ------------------------------------------------------------ listeners

    def _emit(self, kind: str, payload: object) -> None:
        for fn in list(self._listeners):
            try:
                fn(kind, payload)
            except Exception:  # a broken page must never stop the game or lose data
                log.exception("%s: %s listener failed", self.participant_id, kind)

    def _emit_view(self) -> None:
        with self._lock:
            self._emit("view", self._view_locked())

    def _emit_frame(self, frame: Frame) -> None:
        self._emit("frame", frame)

    # ------------------------------------------------------------ worker jobs

    def _submit(self, job: Callable[[], None]) -> None:
        self._jobs.put(("job", job))

    def _work(self) -> None:
        while True:
            try:
                kind, job = self._jobs.get(timeout=_WITHDRAWAL_POLL_S)
            except queue.Empty:
                self._withdraw_if_marked()  # one stat per second while idle
                continue
            if kind is None:
                return
            if kind == "job" and self._stop.is_set():
                continue  # closing: start no more work (wait_idle signals still fire)
            try:
                job()
            except Exception as e:  # record it; the participant's data so far is safe on disk
                log.exception("%s: worker job failed", self.participant_id)
                self.error = e
                self.recorder.event("error", where=getattr(job, "__name__", "?"), message=repr(e))

    def _begin_break(self, pending: _PendingFinetune | None) -> None:
        """Entering BREAK: fine-tune (if due), prepare the next episode, let the pause pass."""
        with self._lock:
            self._ready = False
            self._training = pending is not None
            self._emit_view()
        self._submit(lambda: self._break_job(pending))

    def _break_job(self, pending: _PendingFinetune | None) -> None:
        if pending is not None:
            self._finetune(pending)
        with self._lock:
            self._training = False
            slot, attempt = self._slot(), self._attempt
            if pending is not None:
                self._emit_view()
        if slot is None:
            return
        self._prepare(slot, attempt)
        self.clock.sleep_until(self._pause_until, self._stop)
        if self._stop.is_set():
            return
        with self._lock:
            self._ready = True
            self._emit_view()

    def _prepare(self, slot: Slot, attempt: int) -> None:
        """Build and reset the next episode's env (its terrain can be drawn during the break)."""
        if slot.condition is not None:
            self._copilot(slot.condition)  # load (and restore) it now, not at press_start
        env = AveLunarLander(solo=False, max_steps=slot.max_steps)
        obs, _ = env.reset(seed=self._env_seed(slot))
        key = slot.key(attempt)
        terrain = Terrain(
            episode_key=key,
            polyline=tuple((float(x), float(y)) for x, y in env.terrain),
            flag_x=(float(env.helipad_x1), float(env.helipad_x2)),
            pad_y=float(PAD_Y),
        )
        with self._lock:
            self._prepared = _Prepared(slot, attempt, env, obs, terrain)
            self._terrain = terrain
        self._emit("terrain", terrain)
        self._emit_frame(make_frame(env, key, 0, 1, 0))  # the lander at its start, engines off

    def _env_seed(self, slot: Slot) -> int:
        return derive_seed(self.record.seeds["env"], slot.block, slot.episode)

    def _play(self) -> None:
        prep = self._prepared
        assert prep is not None, "press_start without a prepared episode"
        slot, key = prep.slot, prep.slot.key(prep.attempt)
        cond = self.protocol.conditions[slot.condition] if slot.condition else None
        copilot = self._copilot(slot.condition) if slot.condition else None
        sha = copilot.sha256 if copilot is not None else None
        info = {
            "episode_key": key,
            "block": slot.block,
            "condition": slot.condition,
            "label": slot.label,
            "episode": slot.episode,
            "attempt": prep.attempt,
            "seed": self._env_seed(slot),
            "copilot_sha256": sha,
        }
        terrain = prep.terrain
        # The scene as recorded (episode_start and the episode's .rrd): the analysis and the rerun
        # viewer need not rebuild it from the seed. The env is reset, not yet stepped.
        world = {
            "terrain": [list(pt) for pt in terrain.polyline],
            "flag_x": list(terrain.flag_x),
            "pad_y": terrain.pad_y,
            "pad_chunk": int(prep.env.pad_chunk),
            "start_pose": list(read_pose(prep.env)),
        }
        self.recorder.event("episode_start", max_steps=slot.max_steps, **world, **info)
        self.keys.reset(derive_seed(self.record.seeds["pilot"], slot.block, slot.episode))
        setup = EpisodeSetup(
            key=key,
            env=prep.env,
            obs=prep.obs,
            keys=self.keys,
            recorder=self.recorder,
            copilot=copilot,
            alpha=cond.alpha if cond else 0.0,
            alpha_idle=cond.alpha_idle if cond else 0.0,
            emp=self._empowerment(cond, slot) if cond and cond.c_emp > 0 else None,
            c_emp=cond.c_emp if cond else 0.0,
            on_frame=self._emit_frame,
        )
        result = run_episode(setup, self.clock, self._stop)
        self.loop_stats = [*self.loop_stats[-49:], result]
        if result.outcome is None:  # close() stopped it: the attempt is lost, replayed later
            self.recorder.event("episode_aborted", reason="closed", steps=result.steps, **info)
            return
        summary = {
            **{k: v for k, v in info.items() if k != "episode_key"},  # the recorder adds it
            "outcome": result.outcome,
            "steps": result.steps,
            "return": result.env_return,
            "copilot_return": result.copilot_return,
            "c_emp": cond.c_emp if cond else 0.0,
            "estimator": cond.estimator if cond else None,
            "late_steps": result.late_steps,
            "reanchors": result.reanchors,
        }
        self.recorder.end_episode(key, summary, result.transitions, world)
        pending = None
        if cond is not None and cond.finetune:
            self._feed(self._copilot(cond.name), [result.transitions])
            pending = _PendingFinetune(cond.name, key, result.steps)
        with self._lock:
            self._outcomes.append((slot.block, slot.label, result.outcome))
            self._last_outcome = result.outcome
            self._pos += 1
            self._attempt = 1
            self._prepared = None
            self._pause_until = self.clock.now() + self.protocol.pause_s
            self._training, self._ready = pending is not None, False  # the BREAK view's flags
            last = self._pos >= len(self.plan)
            self._fire(Event.LAST_EPISODE_END if last else Event.EPISODE_END)
            if not last and not self._withdraw_if_marked():
                self._begin_break(pending)
        if last and pending is not None:
            self._finetune(pending)  # keeps the record complete: one checkpoint per episode
            with self._lock:
                self._training = False

    def _empowerment(self, cond: ConditionSpec, slot: Slot) -> EmpowermentBonus:
        cfg = EmpRollouts(
            n_rollouts=self.protocol.empowerment.n_rollouts,
            horizon=self.protocol.empowerment.horizon,
            estimator=cond.estimator,
            settled_velocity_iterations=self.protocol.empowerment.settled_velocity_iterations,
        )
        return EmpowermentBonus(
            cfg, derive_seed(self.record.seeds["empowerment"], slot.block, slot.episode)
        )

    # ------------------------------------------------------------ copilots

    def _copilot(self, condition: str):
        """This participant's copy of ``condition``'s copilot (loaded on first use)."""
        from study_server.copilot.agent import Copilot

        st = self._copilots[condition]
        if st.copilot is None:
            index = self.protocol.condition_names.index(condition)
            copilot = Copilot.load(
                st.checkpoint, seed=derive_seed(self.record.seeds["copilot"], index)
            )
            if st.expected_sha256 is not None and copilot.sha256 != st.expected_sha256:
                raise RuntimeError(
                    f"{st.checkpoint}: sha256 {copilot.sha256} != {st.expected_sha256} recorded"
                )
            tr = [self._load_transitions(k) for k in st.feed_keys]
            self._feed(copilot, tr)
            if st.learner is not None:
                copilot.load_learner(st.learner, st.learner_sha256)
            st.copilot = copilot
        return st.copilot

    def _load_transitions(self, episode_key: str) -> dict[str, np.ndarray]:
        with np.load(inside(self.pdir, f"transitions/{episode_key}.npz")) as z:
            return {k: z[k] for k in z.files}

    @staticmethod
    def _feed(copilot, episodes: list[dict[str, np.ndarray]]) -> None:
        # The one path into the replay buffer, live and on resume.
        for tr in episodes:
            for t in copilot_transitions(tr):
                copilot.add_transition(*t)

    def _finetune(self, p: _PendingFinetune) -> None:
        cond = self.protocol.conditions[p.condition]
        copilot = self._copilot(p.condition)
        before = copilot.sha256
        stats = copilot.finetune(n_updates=p.steps, time_budget_s=cond.finetune_budget_s)
        rel = Path("checkpoints") / f"{p.condition}_{p.episode_key}.pt"
        inside(self.pdir, rel).parent.mkdir(exist_ok=True)
        sha = copilot.save(inside(self.pdir, rel))
        learner_rel = rel.with_suffix(".learner.pt")
        learner_sha = copilot.save_learner(inside(self.pdir, learner_rel))
        self.recorder.event(
            "finetune",
            condition=p.condition,
            episode_key=p.episode_key,
            updates=stats["updates"],
            requested_updates=p.steps,
            seconds=stats["seconds"],
            loss=stats["loss"],
            buffer=len(copilot.learner.buffer),
            checkpoint=str(rel),
            checkpoint_sha256=sha,
            previous_sha256=before,
            learner_state=str(learner_rel),
            learner_state_sha256=learner_sha,
        )
        st = self._copilots[p.condition]
        st.checkpoint, st.expected_sha256 = inside(self.pdir, rel), sha
        st.learner, st.learner_sha256 = inside(self.pdir, learner_rel), learner_sha

    # ------------------------------------------------------------ resume

    def _restore(self, events: list[dict]) -> _PendingFinetune | None:
        """Set the state from a previous run's events; returns a fine-tune the crash cut off."""
        phase: Phase | None = None
        for e in events:
            if e.get("type") == "phase":
                phase = Phase(e["phase"])
        if phase is None:  # first connection of a new participant
            self._enter(Phase.CONSENT, "connect")
            return None

        ends = [e for e in events if e.get("type") == "episode_end"]
        ended_keys = {e["episode_key"] for e in ends}
        aborted_keys = {e["episode_key"] for e in events if e.get("type") == "episode_aborted"}
        starts = [e for e in events if e.get("type") == "episode_start"]
        done_slots = {(e["block"], e["episode"]) for e in ends}
        pos = 0
        while pos < len(self.plan) and (self.plan[pos].block, self.plan[pos].episode) in done_slots:
            pos += 1
        for e in starts:  # attempts the previous server never finished
            if e["episode_key"] not in ended_keys and e["episode_key"] not in aborted_keys:
                fields = {k: e[k] for k in ("block", "condition", "label", "episode", "attempt")}
                self.recorder.event(
                    "episode_aborted", reason="server_restart", episode_key=e["episode_key"],
                    seed=e.get("seed"), copilot_sha256=e.get("copilot_sha256"), **fields,
                )  # fmt: skip
        self._pos = pos
        if pos < len(self.plan):
            slot = self.plan[pos]
            tried = [
                e["attempt"]
                for e in starts
                if (e["block"], e["episode"]) == (slot.block, slot.episode)
            ]
            self._attempt = max(tried, default=0) + 1
        self._outcomes = [(e["block"], e.get("label"), e["outcome"]) for e in ends]
        self._last_outcome = ends[-1]["outcome"] if ends else None

        pending = None
        finetunes = [e for e in events if e.get("type") == "finetune"]
        for name, st in self._copilots.items():
            mine = [e for e in finetunes if e.get("condition") == name]
            # The weights this copilot has now: those of its latest fine-tune, or those its
            # latest episode ran with; a checkpoint file changed since then is refused at load.
            for e in events:
                if e.get("condition") != name:
                    continue
                if e.get("type") == "finetune":
                    st.checkpoint = inside(self.pdir, e["checkpoint"])
                    st.expected_sha256 = e["checkpoint_sha256"]
                    # Folders written before learner states existed resume with a fresh Adam.
                    learner = e.get("learner_state")
                    st.learner = inside(self.pdir, learner) if learner else None
                    st.learner_sha256 = e.get("learner_state_sha256")
                elif e.get("type") == "episode_start":
                    st.expected_sha256 = e.get("copilot_sha256")
            cond = self.protocol.conditions[name]
            played = [e for e in ends if e.get("condition") == name]
            if cond.finetune:
                st.feed_keys = [e["episode_key"] for e in played]
                tuned = {e["episode_key"] for e in mine}
                if played and played[-1]["episode_key"] not in tuned:
                    last = played[-1]
                    pending = _PendingFinetune(name, last["episode_key"], int(last["steps"]))

        self._phase = phase
        if phase in (Phase.BREAK, Phase.PLAYING):
            phase = Phase.SURVEY if pos >= len(self.plan) else Phase.BREAK
        self.recorder.event(
            "resumed", phase=phase.value, recorded_phase=self._phase.value, next_index=pos,
            attempt=self._attempt,
        )  # fmt: skip
        if phase != self._phase:
            self._enter(phase, "resume")
        self._pause_until = self.clock.now()
        return pending
