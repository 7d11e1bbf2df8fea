"""The game loop of one session: the shared-control episode at a fixed 50 Hz, keys in, frames out.

One call of ``run_episode`` plays one episode on the calling thread (the session's worker). The
step itself (pilot action -> control sharing -> ``env.step`` -> reward with the bonus -> the
copilot's transitions) is ``copilot.episode.Episode``'s, the same code that trains copilots; this
module adds only what live play needs, per step:

1. the clock: the step waits for its deadline;
2. the ``KeySource`` is read exactly once -> the held key mask; ``KeyboardPilot`` turns it into
   the human's action, and the pilot "acts" (``ControlSpec.alpha``) while a key is held, else
   ``alpha_idle`` applies;
3. ``Episode.step``, with the empowerment bonus deferred (``EpisodeSetup.defer_bonus``): the
   copilot acts on Q-values, the bonus is only its training reward, so the bonuses are computed
   after the episode's last step (``Episode.settle_bonus``, before the arrays are handed over;
   in a child process of their own with ``EpisodeSetup.bonus_pool``) instead of in each step,
   where they were about 1.4 of a step's 1.8 ms (``bench --sections server``); an aborted
   episode feeds no copilot and its bonuses are never computed;
4. the pose after the step (lander and legs, ``read_pose``), read once for both of:
5. ``Recorder.log_step`` (it only queues) and one ``Frame`` to the listeners.

The episode's arrays (``Episode.arrays`` plus the keys, their sequence numbers and timestamps, and
the poses) are handed over at its end; the session feeds them to the copilot through
``copilot.episode.transitions``, the same function that restores them from disk on resume.

Where a step's time goes, and why the bonus is deferred (one session, each part timed over 646
steps of six episodes, load average 1.9 on 2 cores): ``Copilot.act`` 0.26 ms, ``env.step`` 0.11
ms, the empowerment bonus 1.39 ms (p99 3.2 ms), the pose 0.02 ms; ``Recorder.log_step`` only
queues (about 1.5 us; the journal line, 9 us, is written on the recorder's thread); the frame
goes to each page's own worker thread, whose scene push costs about 0.5 ms (``web/scene.py``).
The bonus is three quarters of the step and only the copilot's training reward, so it is
computed after the episode from the per-step snapshots (``env.snapshot()``, 10-25 us each) with
the same RNG draws in the same order: the columns are bit-identical (``tests/test_episode.py``).
That takes a 500-step episode's bonuses (about 0.7 s) off the loop and puts them before the
episode is recorded, on the session's worker, ahead of the fine-tune. Settled in this process,
it would still hold the GIL against every other session's loop; ``serve`` settles in a child
process instead (``server/bonus_pool.py``). The fine-tunes stay here (each copilot's replay
buffer and learner state live with its session; the update's arithmetic runs in C++ without the
GIL, ``copilot/native.py``), and ``serve --workers`` (``web/workers.py``) spreads participants
over processes; ``bench --sections load`` measures them through the real server.

Timing: steps are scheduled by absolute deadlines ``t0 + k / 50`` (not ``sleep(0.02)``), so the
step cost and the sleep's overshoot never accumulate into drift. After a stall longer than
``MAX_LAG_S`` (the machine froze, a debugger) the schedule is re-anchored instead of running the
missed steps back-to-back, which would fast-forward the game under the participant's hands.
The ``Clock`` is real time, or ``AcceleratedClock`` (virtual time, no sleeping) for bots and tests.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np

from study_server.copilot.episode import Columns, ControlSpec, Episode
from study_server.lander.empowerment import EmpowermentBonus
from study_server.lander.env import NOOP, AveLunarLander
from study_server.lander.keys import ALL_KEYS, action_to_mask
from study_server.lander.pilots import KeyboardPilot, Pilot
from study_server.server import metrics
from study_server.server.recorder import Recorder, StepRecord

if TYPE_CHECKING:
    from study_server.copilot.agent import Copilot
    from study_server.server.bonus_pool import BonusPool

HZ = 50.0
MAX_LAG_S = 0.25  # a step later than this re-anchors the schedule (no catch-up burst)


# ---------------------------------------------------------------- clocks


class Clock(Protocol):
    """Where the loop's time comes from. ``realtime`` clocks sleep; accelerated ones do not."""

    realtime: bool

    def now(self) -> float: ...

    def sleep_until(self, t: float, stop: threading.Event | None = None) -> None: ...


class RealClock:
    """Monotonic wall time; ``sleep_until`` wakes early when ``stop`` is set."""

    realtime = True

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t: float, stop: threading.Event | None = None) -> None:
        dt = t - time.perf_counter()
        if dt <= 0:
            return
        if stop is None:
            time.sleep(dt)
        else:
            stop.wait(dt)


class AcceleratedClock:
    """Virtual time that jumps to each deadline: a bot plays as fast as the CPU allows.

    Pauses (the minimum break between episodes) pass in virtual time too, so a bot never waits
    for them, while the same code path as in real time decides when starting is allowed.
    """

    realtime = False

    def __init__(self, start: float = 0.0):
        self._t = start
        self._lock = threading.Lock()

    def now(self) -> float:
        return self._t

    def sleep_until(self, t: float, stop: threading.Event | None = None) -> None:
        with self._lock:
            if t > self._t:
                self._t = t
        # Let other threads (the bot, the recorder's writer) run: virtual time has no sleep that
        # would otherwise release the GIL.
        time.sleep(0)


# ---------------------------------------------------------------- key sources


class KeyState(NamedTuple):
    """The held-key mask (bit 1 Up, 2 Left, 4 Right), the sender's sequence number and clock."""

    mask: int
    seq: int
    client_ms: float


NO_KEYS = KeyState(0, -1, float("nan"))


class KeySource(Protocol):
    """What the loop reads the human's keys from, exactly once per step, and what the browser's
    key messages are given to (``set``)."""

    def set(self, mask: int, seq: int, client_ms: float) -> None: ...

    def reset(self, seed: int) -> None: ...

    def read(self, obs: np.ndarray) -> KeyState: ...


class LatestKeys:
    """The mask the browser last sent through ``Session.set_keys``.

    ``set`` rebinds one immutable tuple: atomic under the GIL, so the viser callback thread and the
    game loop never need a lock and ``set`` stays trivial.
    """

    def __init__(self) -> None:
        self._state = NO_KEYS

    def set(self, mask: int, seq: int, client_ms: float) -> None:
        self._state = KeyState(int(mask) & ALL_KEYS, int(seq), float(client_ms))

    def reset(self, seed: int) -> None:
        # A key still held from the break stays held: the participant may start with Up down.
        pass

    def read(self, obs: np.ndarray) -> KeyState:
        return self._state


class PilotKeys(LatestKeys):
    """A scripted pilot typing on the keyboard: its action becomes a mask that goes through the
    same ``set`` path as the browser's, then through ``KeyboardPilot`` like a human's keys.

    The pilot is queried exactly once per step (in ``read``) and reset with each episode's seed.
    """

    def __init__(self, pilot: Pilot):
        super().__init__()
        self.pilot = pilot
        self._seq = 0

    def reset(self, seed: int) -> None:
        self.pilot.reset(seed)

    def read(self, obs: np.ndarray) -> KeyState:
        self._seq += 1
        self.set(action_to_mask(int(self.pilot.act(obs))), self._seq, time.time() * 1e3)
        return super().read(obs)


# ---------------------------------------------------------------- one episode


@dataclass(frozen=True)
class Frame:
    """One rendered step (see docs/architecture.md)."""

    episode_key: str
    step: int
    lander: tuple[float, float, float]
    legs: tuple[tuple[float, float, float], tuple[float, float, float]]
    main_on: bool
    side: int
    keys: int


Pose = tuple[float, float, float, float, float, float, float, float, float]


def read_pose(env: AveLunarLander) -> Pose:
    """The lander's and both legs' (x, y, angle) in metres and radians, ``env.legs`` order.

    Box2D keeps single precision, so these 9 floats are exact in float32 too. Read once per step
    and shared by the frame and the recorder (``StepRecord.pose``).
    """
    st = env.render_state()
    (x, y, a), (l0, l1) = st["lander"], st["legs"]
    return (
        float(x), float(y), float(a), float(l0[0]), float(l0[1]), float(l0[2]),
        float(l1[0]), float(l1[1]), float(l1[2]),
    )  # fmt: skip


def frame_from_pose(pose: Pose, episode_key: str, step: int, action: int, keys: int) -> Frame:
    return Frame(
        episode_key=episode_key,
        step=step,
        lander=pose[0:3],
        legs=(pose[3:6], pose[6:9]),
        main_on=action >= 3,
        side=(-1, 0, 1)[action % 3],
        keys=keys,
    )


def make_frame(env: AveLunarLander, episode_key: str, step: int, action: int, keys: int) -> Frame:
    return frame_from_pose(read_pose(env), episode_key, step, action, keys)


@dataclass
class EpisodeSetup:
    """Everything one episode needs; built by the session, consumed by ``run_episode``."""

    key: str
    env: AveLunarLander  # already reset with the episode's seed
    obs: np.ndarray  # the observation reset returned
    keys: KeySource
    recorder: Recorder | None
    copilot: Copilot | None = None  # None = solo (practice)
    spec: ControlSpec | None = None  # the condition's; needed with a copilot
    bonus: EmpowermentBonus | None = None  # spec.bonus(seed) of this episode
    defer_bonus: bool = True  # computed after the episode (Episode.settle_bonus), not per step
    bonus_pool: BonusPool | None = None  # where settle_bonus runs (None: this thread)
    on_frame: Callable[[Frame], None] | None = None
    hz: float = HZ


@dataclass
class EpisodeResult:
    """How an episode went; ``outcome`` is None when it was stopped before its end."""

    outcome: str | None
    steps: int
    env_return: float
    copilot_return: float
    transitions: dict[str, np.ndarray]  # the episode's arrays (its .npz)
    step_times: np.ndarray  # clock time at the start of each step (s)
    late_steps: int  # steps that started more than one period after their deadline
    reanchors: int  # stalls longer than MAX_LAG_S
    step_cost_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # compute per step
    bonus_s: float = 0.0  # computing the deferred bonuses after the last step


def run_episode(setup: EpisodeSetup, clock: Clock, stop: threading.Event) -> EpisodeResult:
    """Play one episode at ``setup.hz`` until it ends or ``stop`` is set."""
    episode = Episode(
        setup.env, setup.obs, setup.copilot, setup.spec, setup.bonus, defer_bonus=setup.defer_bonus
    )
    records: list[StepRecord] = []  # the recorder's, to complete once the bonuses are settled
    keyboard = KeyboardPilot()
    period = 1.0 / setup.hz
    live = Columns()  # what only live play has: keys, their timing, poses
    outcome: str | None = None
    step_times: list[float] = []
    costs: list[float] = []
    late = reanchors = 0
    t0 = clock.now()
    k = 0
    while True:
        deadline = t0 + k * period
        clock.sleep_until(deadline, stop)
        if stop.is_set():
            break
        now = clock.now()
        lag = now - deadline
        was_late = MAX_LAG_S >= lag > period
        if lag > MAX_LAG_S:
            t0, reanchors = now - k * period, reanchors + 1
        elif was_late:
            late += 1
        if clock.realtime:  # the Prometheus endpoint's loop rate (server/metrics.py)
            metrics.step(now - step_times[-1] if step_times else None, was_late)
        step_times.append(now)

        ks = setup.keys.read(episode.obs)  # exactly once per step
        keyboard.set_keys(ks.mask)
        step = episode.step(keyboard.act(episode.obs), pilot_active=keyboard.any_key_held)
        server_t = time.time()
        # The pose after the step: the recording's path then ends where the lander did.
        pose = read_pose(setup.env)
        if setup.recorder is not None:
            record = StepRecord(
                step=k,
                frame_seq=ks.seq,
                client_ms=ks.client_ms,
                obs=step.obs,
                keys=ks.mask,
                human_action=step.pilot_action,
                copilot_action=step.copilot_action,
                executed_action=step.executed_action,
                reward=step.reward,
                emp_bonus=step.emp_bonus,
                copilot_reward=step.copilot_reward,
                server_t=server_t,
                pose=pose,
            )
            if episode.unsettled:
                records.append(record)
            setup.recorder.log_step(setup.key, record)
        live.add(keys=ks.mask, key_seq=ks.seq, client_ms=ks.client_ms, server_t=server_t, pose=pose)
        if setup.on_frame is not None:
            setup.on_frame(frame_from_pose(pose, setup.key, k + 1, step.executed_action, ks.mask))
        costs.append(clock.now() - now)
        k += 1
        if step.ended:
            outcome = step.outcome
            break

    t_settle = time.perf_counter()
    if outcome is not None:  # an aborted episode feeds no copilot: its bonuses stay uncomputed
        episode.settle_bonus(setup.bonus_pool)
        _complete(records, episode)
    settle_s = time.perf_counter() - t_settle
    transitions = {**episode.arrays(), **live.arrays()} if k else {}
    sums = episode.totals()
    return EpisodeResult(
        outcome=outcome,
        steps=k,
        env_return=float(sums.env_return),
        copilot_return=float(sums.copilot_return),
        transitions=transitions,
        step_times=np.asarray(step_times),
        late_steps=late,
        reanchors=reanchors,
        step_cost_s=np.asarray(costs),
        bonus_s=settle_s,
    )


def _complete(records: list[StepRecord], episode: Episode) -> None:
    """The settled bonuses into the steps the recorder holds. It writes the episode's .rrd from
    these records at ``end_episode``, after this; only its crash journal (deleted once that .rrd
    is written) may have some steps without them."""
    cols = episode.columns.cols
    for rec in records:
        rec.emp_bonus = float(cols["emp_bonus"][rec.step])
        if "copilot_reward" in cols:
            rec.copilot_reward = float(cols["copilot_reward"][rec.step])


__all__ = [
    "HZ",
    "NOOP",
    "AcceleratedClock",
    "Clock",
    "EpisodeResult",
    "EpisodeSetup",
    "Frame",
    "KeySource",
    "KeyState",
    "LatestKeys",
    "PilotKeys",
    "RealClock",
    "frame_from_pose",
    "make_frame",
    "read_pose",
    "run_episode",
]
