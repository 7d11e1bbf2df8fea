"""The episode runner: prepares an episode, plays it, fine-tunes its copilot, and returns what
happened (``Played``, ``Aborted``; ``Finetuned``, ``FinetuneFailed``) for the session to act on.

It records what it does (``episode_start``, ``episode_end`` and the episode's files, an aborted
attempt's steps kept aside, ``finetune`` or the fine-tune's ``error``) but fires no transition
and holds no session state: ``Session`` decides what comes next from the result. It runs on the
session's worker thread only.
"""

from __future__ import annotations

import logging
import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study_server.event_log import Kind
from study_server.lander.env import PAD_Y, AveLunarLander
from study_server.server.bonus_pool import BonusPool
from study_server.server.condition_copilot import ConditionCopilot, PendingFinetune
from study_server.server.game_loop import (
    Clock,
    EpisodeResult,
    EpisodeSetup,
    Frame,
    KeySource,
    make_frame,
    read_pose,
    run_episode,
)
from study_server.server.page_quality import PageQuality
from study_server.server.participant_folder import inside
from study_server.server.plan import Slot, derive_seed
from study_server.server.protocol import Protocol
from study_server.server.recorder import Recorder
from study_server.server.session.view import Terrain
from study_server.server.storage import ParticipantRecord
from study_server.writes import WriteFailed

log = logging.getLogger(__name__)


@dataclass
class Prepared:
    """The next episode, built and reset (its terrain can be drawn during the break)."""

    slot: Slot
    attempt: int
    env: AveLunarLander
    obs: np.ndarray
    terrain: Terrain


@dataclass(frozen=True)
class Played:
    """The episode ended (landed, crashed, flew off, out of time) and is recorded."""

    slot: Slot
    outcome: str
    pending: PendingFinetune | None  # its copilot's fine-tune, due now (None: solo, or none)


@dataclass(frozen=True)
class Aborted:
    """The attempt stopped before its end (the page went away, or the session closed); nothing
    is recorded yet: ``record_aborted`` does it once the session knows the reason."""

    prep: Prepared
    info: dict  # the attempt's identity, as its episode_start has it
    steps: int
    quality: dict  # what the page measured


@dataclass(frozen=True)
class Finetuned:
    fields: dict  # the ``finetune`` event's


@dataclass(frozen=True)
class FinetuneFailed:
    message: str  # the last line of the traceback


def last_line(e: BaseException) -> str:
    """The last line of ``e``'s traceback (``Type: message``), for the event log."""
    return traceback.format_exception_only(e)[-1].strip()


class EpisodeRunner:
    """Prepares, plays and fine-tunes one participant's episodes (see the module docstring)."""

    def __init__(
        self,
        pdir: Path,
        record: ParticipantRecord,
        protocol: Protocol,
        recorder: Recorder,
        *,
        clock: Clock,
        keys: KeySource,
        quality: PageQuality,
        bonus_pool: BonusPool | None,
        on_frame: Callable[[Frame], None],
    ):
        self.pdir, self.record, self.recorder = pdir, record, recorder
        self.clock, self.keys, self.quality = clock, keys, quality
        self.bonus_pool, self.on_frame = bonus_pool, on_frame
        self.copilots = {
            name: ConditionCopilot(
                spec,
                protocol.control(name),
                pdir,
                seed=derive_seed(record.seeds["copilot"], index),
                load_arrays=self._load_transitions,
            )
            for index, (name, spec) in enumerate(protocol.conditions.items())
        }
        self.loop_stats: list[EpisodeResult] = []  # last episodes' timing (bench reads it)

    def env_seed(self, slot: Slot) -> int:
        return derive_seed(self.record.seeds["env"], slot.block, slot.episode)

    def prepare(self, slot: Slot, attempt: int) -> Prepared:
        """Build and reset the episode's env; its copilot is loaded (and restored) now, not at
        the start."""
        if slot.condition is not None:
            self.copilots[slot.condition].copilot()
        env = AveLunarLander(solo=False, max_steps=slot.max_steps)
        obs, _ = env.reset(seed=self.env_seed(slot))
        terrain = Terrain(
            episode_key=slot.key(attempt),
            polyline=tuple((float(x), float(y)) for x, y in env.terrain),
            flag_x=(float(env.helipad_x1), float(env.helipad_x2)),
            pad_y=float(PAD_Y),
        )
        return Prepared(slot, attempt, env, obs, terrain)

    @staticmethod
    def start_frame(prep: Prepared) -> Frame:
        """The lander at its start, engines off."""
        return make_frame(prep.env, prep.terrain.episode_key, 0, 1, 0)

    def play(
        self,
        prep: Prepared,
        begin: Callable[[], tuple[threading.Event, dict]],
        seen_for_log: Callable[[], float | None],
    ) -> Played | Aborted:
        """Play ``prep`` to its end. ``begin`` (called once, just before ``episode_start`` is
        recorded) returns the event that stops this attempt and the break's timing fields."""
        slot, key = prep.slot, prep.slot.key(prep.attempt)
        cc = self.copilots[slot.condition] if slot.condition else None
        copilot = cc.copilot() if cc is not None else None
        info = {
            "episode_key": key,
            "block": slot.block,
            "condition": slot.condition,
            "label": slot.label,
            "episode": slot.episode,
            "attempt": prep.attempt,
            "seed": self.env_seed(slot),
            "copilot_sha256": copilot.sha256 if copilot is not None else None,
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
        stop, timing = begin()
        self.recorder.event(Kind.EPISODE_START, max_steps=slot.max_steps, **world, **info, **timing)
        self.keys.reset(derive_seed(self.record.seeds["pilot"], slot.block, slot.episode))
        emp_seed = derive_seed(self.record.seeds["empowerment"], slot.block, slot.episode)
        setup = EpisodeSetup(
            key=key,
            env=prep.env,
            obs=prep.obs,
            keys=self.keys,
            recorder=self.recorder,
            copilot=copilot,
            spec=cc.control if cc is not None else None,
            bonus=cc.control.bonus(emp_seed) if cc is not None else None,
            on_frame=self.on_frame,
            bonus_pool=self.bonus_pool,
        )
        self.quality.begin(key)
        result = run_episode(setup, self.clock, stop)
        quality = self.quality.finish()
        self.loop_stats = [*self.loop_stats[-49:], result]
        if result.outcome is None:  # aborted or closed: the attempt is lost and replayed
            return Aborted(prep, info, result.steps, quality)
        summary = {
            **{k: v for k, v in info.items() if k != "episode_key"},  # the recorder adds it
            "outcome": result.outcome,
            "steps": result.steps,
            "return": result.env_return,
            "copilot_return": result.copilot_return,
            "c_emp": cc.control.c_emp if cc is not None else 0.0,
            "estimator": cc.spec.estimator if cc is not None else None,
            "late_steps": result.late_steps,
            "reanchors": result.reanchors,
            **quality,
            "last_seen": seen_for_log(),
        }
        self.recorder.end_episode(key, summary, result.transitions, world)
        if slot.ends_block:
            self.recorder.rebuild_session_soon()  # per block: a rebuild re-reads every episode
        pending = None
        if cc is not None and cc.spec.finetune:
            cc.feed(key, result.transitions)
            pending = PendingFinetune(cc.name, key, result.steps)
        return Played(slot, result.outcome, pending)

    def record_aborted(self, a: Aborted, reason: str, last_seen: float | None) -> None:
        """An attempt stopped before its end: recorded, its steps kept aside by the recorder; it
        feeds no copilot and counts in no outcome."""
        self.recorder.event(
            Kind.EPISODE_ABORTED, reason=reason, steps=a.steps, **a.info, **a.quality,
            last_seen=last_seen,
        )  # fmt: skip
        self.recorder.abort_episode(a.info["episode_key"])

    def record_unfinished(self, start: dict, reason: str) -> None:
        """An attempt the previous session started and never finished (``reading.cut_reason``
        says why): recorded as aborted."""
        fields = {k: start[k] for k in ("block", "condition", "label", "episode", "attempt")}
        self.recorder.event(
            Kind.EPISODE_ABORTED, reason=reason, episode_key=start["episode_key"],
            seed=start.get("seed"), copilot_sha256=start.get("copilot_sha256"), **fields,
        )  # fmt: skip

    def finetune(self, p: PendingFinetune) -> Finetuned | FinetuneFailed:
        """Fine-tune ``p``'s copilot; a failure is recorded and the copilot goes on as it was.
        A refused write (``WriteFailed``) is not the fine-tune's fault: it is raised."""
        cc = self.copilots[p.condition]
        try:
            fields = cc.finetune(p)
        except WriteFailed:
            cc.discard()
            raise
        except Exception as e:
            log.exception("%s: fine-tune of %s failed", self.record.id, p.episode_key)
            cc.discard()
            self.recorder.event(
                Kind.ERROR, where="finetune", message=last_line(e), condition=p.condition,
                episode_key=p.episode_key,
                recovery=f"goes on with the last good checkpoint {cc.checkpoint.name} "
                f"(sha256 {cc.expected_sha256 or 'of the protocol checkpoint'})",
            )  # fmt: skip
            return FinetuneFailed(last_line(e))
        self.recorder.event(Kind.FINETUNE, **fields)
        return Finetuned(fields)

    def recorded(self, key: str) -> bool:
        """Whether any file of the attempt ``key`` is on disk (its recording or journal, its
        transitions, a checkpoint fine-tuned on it): such a key is never written again."""
        return (
            any((self.pdir / "rrd").glob(f"{key}.*"))
            or (self.pdir / "transitions" / f"{key}.npz").exists()
            or any((self.pdir / "checkpoints").glob(f"*_{key}.*"))
        )

    def discard(self) -> None:
        """Free the copilots' weights and replay buffers (the session is let go of)."""
        for cc in self.copilots.values():
            cc.discard()

    def _load_transitions(self, episode_key: str) -> dict[str, np.ndarray]:
        with np.load(inside(self.pdir, Path("transitions") / f"{episode_key}.npz")) as z:
            return {k: z[k] for k in z.files}
