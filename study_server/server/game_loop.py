"""The game loop of one session: a fixed 50 Hz step of the Lunar Lander, keys in, frames out.

One call of ``run_episode`` plays one episode on the calling thread (the session's worker).
Per step, in this order (paper section 4.2; where the original code differed: ``docs/paper.md``):

1. the ``KeySource`` is read exactly once -> the held key mask;
2. ``KeyboardPilot`` turns the mask into the human's discrete action;
3. with a copilot: ``Copilot.act(obs, human_action, alpha)`` pushes the human's action into the
   copilot's history *at this step* and applies control sharing (``alpha`` while a key is held,
   ``alpha_idle`` while none is: the copilot then acts freely); without one (practice) the human's
   action is executed;
4. ``env.step``; the empowerment bonus of the new state when the condition has ``c_emp > 0`` (about
   1 ms on the loop, measured in ``study-server bench``; the terminal reward replaces it);
5. the pose after the step (lander and legs, ``read_pose``), read once for both of:
6. ``Recorder.log_step`` (it only queues) and one ``Frame`` to the listeners.

Transitions are kept in memory and handed over at episode end: the session feeds them to the
copilot with the same code that restores them from disk on resume, so a resumed copilot sees
exactly what a live one would have seen.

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
from typing import Any, NamedTuple, Protocol

import numpy as np

from study_server.lander.env import NOOP, OBS_DIM, PAD_OBS_INDEX, AveLunarLander
from study_server.lander.pilots import KEY_LEFT, KEY_RIGHT, KEY_UP, KeyboardPilot
from study_server.server.recorder import Recorder, StepRecord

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


def action_to_mask(action: int) -> int:
    """The held-key mask that ``KeyboardPilot`` turns back into ``action`` (every 0..5 has one)."""
    side = (KEY_LEFT, 0, KEY_RIGHT)[action % 3]
    return (KEY_UP if action >= 3 else 0) | side


class KeyState(NamedTuple):
    """The held-key mask (bit 1 Up, 2 Left, 4 Right), the sender's sequence number and clock."""

    mask: int
    seq: int
    client_ms: float


NO_KEYS = KeyState(0, -1, float("nan"))


class KeySource(Protocol):
    """What the loop reads the human's keys from, exactly once per step."""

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
        self._state = KeyState(int(mask) & 0b111, int(seq), float(client_ms))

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

    def __init__(self, pilot: Any):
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
    copilot: Any | None = None  # study_server.copilot.agent.Copilot; None = solo (practice)
    alpha: float = 0.0
    alpha_idle: float = 0.0
    emp: Any | None = None  # study_server.lander.empowerment.EmpowermentBonus: emp(env) -> float
    c_emp: float = 0.0
    on_frame: Callable[[Frame], None] | None = None
    hz: float = HZ


@dataclass
class EpisodeResult:
    """How an episode went; ``outcome`` is None when it was stopped before its end."""

    outcome: str | None
    steps: int
    env_return: float
    copilot_return: float
    transitions: dict[str, np.ndarray]
    step_times: np.ndarray  # clock time at the start of each step (s)
    late_steps: int  # steps that started more than one period after their deadline
    reanchors: int  # stalls longer than MAX_LAG_S
    step_cost_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # compute per step


class _Columns:
    """Per-step arrays grown by appending; stacked once at episode end."""

    def __init__(self) -> None:
        self.cols: dict[str, list] = {}

    def add(self, **values: Any) -> None:
        for k, v in values.items():
            self.cols.setdefault(k, []).append(v)

    def arrays(self, dtypes: dict[str, Any]) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=dtypes.get(k)) for k, v in self.cols.items()}


_DTYPES = {
    "obs": np.float32,
    "next_obs": np.float32,
    "keys": np.int8,
    "human_action": np.int8,
    "copilot_action": np.int8,  # only with a copilot, as copilot_obs and copilot_reward
    "executed_action": np.int8,
    "reward": np.float32,
    "emp_bonus": np.float32,
    "copilot_reward": np.float32,
    "done": np.bool_,
    "copilot_obs": np.float32,
    "key_seq": np.int64,
    "client_ms": np.float64,
    "server_t": np.float64,
    "pose": np.float32,  # lossless: Box2D is single precision
}


def run_episode(setup: EpisodeSetup, clock: Clock, stop: threading.Event) -> EpisodeResult:
    """Play one episode at ``setup.hz`` until it ends or ``stop`` is set."""
    env, copilot, emp = setup.env, setup.copilot, setup.emp
    use_emp = emp is not None and setup.c_emp > 0.0
    keyboard = KeyboardPilot()
    period = 1.0 / setup.hz
    cols = _Columns()
    obs = setup.obs
    if copilot is not None:
        copilot.reset_episode()
    outcome: str | None = None
    env_return = copilot_return = 0.0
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
        if lag > MAX_LAG_S:
            t0, reanchors = now - k * period, reanchors + 1
        elif lag > period:
            late += 1
        step_times.append(now)

        ks = setup.keys.read(obs)  # exactly once per step
        keyboard.set_keys(ks.mask)
        human = int(keyboard.act(obs))
        if copilot is not None:
            alpha = setup.alpha if ks.mask else setup.alpha_idle
            executed = int(copilot.act(obs, human, alpha))
            copilot_obs = copilot.observation()
            greedy: int | None = int(np.argmax(copilot.last_q))  # its own choice, for the record
        else:
            executed, copilot_obs, greedy = human, None, None
        next_obs, reward, terminated, truncated, info = env.step(executed)
        ended = terminated or truncated
        # The terminal reward replaces the step reward and its bonus, as in the original
        # (yuqingd/ave empowerment_lander/envs/lunar_lander_emp.py:396-400).
        bonus = float(emp(env)) if use_emp and not ended else None
        copilot_reward = reward + setup.c_emp * (bonus or 0.0) if copilot is not None else None
        server_t = time.time()
        # The pose after the step: the recording's path then ends where the lander did.
        pose = read_pose(env)

        if setup.recorder is not None:
            setup.recorder.log_step(
                setup.key,
                StepRecord(
                    step=k,
                    frame_seq=ks.seq,
                    client_ms=ks.client_ms,
                    obs=obs,
                    keys=ks.mask,
                    human_action=human,
                    copilot_action=greedy,
                    executed_action=executed,
                    reward=reward,
                    emp_bonus=bonus,
                    copilot_reward=copilot_reward,
                    server_t=server_t,
                    pose=pose,
                ),
            )
        cols.add(
            obs=obs, next_obs=next_obs, keys=ks.mask, human_action=human,
            executed_action=executed, reward=reward, done=terminated, key_seq=ks.seq,
            client_ms=ks.client_ms, server_t=server_t, pose=pose,
            emp_bonus=np.nan if bonus is None else bonus,
        )  # fmt: skip
        if copilot is not None:
            cols.add(copilot_obs=copilot_obs, copilot_action=greedy, copilot_reward=copilot_reward)
            copilot_return += copilot_reward
        env_return += reward
        if setup.on_frame is not None:
            setup.on_frame(frame_from_pose(pose, setup.key, k + 1, executed, ks.mask))
        costs.append(clock.now() - now)
        obs = next_obs
        k += 1
        if ended:
            outcome = info["outcome"]
            break

    transitions = cols.arrays(_DTYPES) if k else {}
    return EpisodeResult(
        outcome=outcome,
        steps=k,
        env_return=float(env_return),
        copilot_return=float(copilot_return),
        transitions=transitions,
        step_times=np.asarray(step_times),
        late_steps=late,
        reanchors=reanchors,
        step_cost_s=np.asarray(costs),
    )


def copilot_transitions(tr: dict[str, np.ndarray]) -> list[tuple]:
    """(obs129, action, reward, next_obs129, done) of an episode's recorded arrays.

    The 129-dim observation of step t + 1 holds the pilot's action of step t + 1, so it is only
    known one step later: ``next_obs129[t] = copilot_obs[t + 1]``. After the last step there is
    no next pilot action; its next observation is the final env observation with the history as
    it stood (it only matters for a timeout, where DQN bootstraps from it).
    """
    if "copilot_obs" not in tr or len(tr["copilot_obs"]) == 0:
        return []
    o = tr["copilot_obs"]
    last = o[-1].copy()  # = Copilot.observation_for(final obs): pad masked, history unchanged
    last[:OBS_DIM] = tr["next_obs"][-1]
    last[PAD_OBS_INDEX] = 0.0
    nxt = np.concatenate([o[1:], last[None]], axis=0)
    return [
        (o[t], int(tr["executed_action"][t]), float(tr["copilot_reward"][t]), nxt[t],
         bool(tr["done"][t]))
        for t in range(len(o))
    ]  # fmt: skip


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
    "action_to_mask",
    "copilot_transitions",
    "frame_from_pose",
    "make_frame",
    "read_pose",
    "run_episode",
]
