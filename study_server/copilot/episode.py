"""One episode of shared control: the step that live play and training both run.

Per step, in this order (the AvE paper's Algorithm 1 with Reddy et al.'s control sharing):

1. the pilot's action for the current observation comes in (``Episode.step``'s argument: the
   human's keys through ``KeyboardPilot``, or a simulated pilot queried once by the caller);
2. with a copilot, ``Copilot.act(obs, pilot_action, alpha)`` pushes the pilot's action into the
   copilot's history *at this step* and shares control (``ControlSpec.alpha`` while the pilot
   acts, ``alpha_idle`` while it does not: a human holding no key); without one (practice, or a
   pilot alone) the pilot's action is executed;
3. ``env.step``; the empowerment bonus of the state reached when the spec asks for one, except on
   the episode's last step: the terminal reward replaces the step reward, and the bonus with it.
   With ``defer_bonus`` the step only keeps the state (``env.snapshot()``, 10-25 us) and
   ``settle_bonus()`` computes the bonuses after the episode, the same calls in the same order:
   the copilot acts on its Q-values, never on a reward, so nothing in the episode depends on them
   (live play defers: a bonus is about three quarters of a step's compute);
4. the copilot's reward ``r + c_emp * bonus``;
5. the step's record (``Step``) and its columns (``Episode.arrays``), and the copilot's
   transitions as each becomes complete.

The transition of step t is ``(o_t, a_t, r_t, o_{t+1}, terminated_t)`` in the copilot's own
observation (``Copilot.observation``). ``o_{t+1}`` holds the pilot's step t + 1 action, so the
transition is complete one step later; after the last step there is no next pilot action and
``o_{t+1}`` is ``Copilot.observation_for(final obs)`` (the history as it stood), which the columns
keep as ``copilot_final_obs``. ``transitions(arrays)`` reads them back from the columns, so the
transitions of an episode are the same whether taken live, after it, or from its ``.npz`` on
disk: one rule, here, and nobody else knows the copilot's observation layout.

What the callers add: live play (``server.game_loop``) the clock, the keys, the recorder and the
frames; training (``copilot.train``) the replay buffer and the gradient steps. Neither computes any
part of the step itself.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np

from study_server.lander.empowerment import EmpowermentBonus, EmpowermentConfig
from study_server.lander.env import AveLunarLander, Snapshot
from study_server.lander.in_place import InPlaceBonus
from study_server.original_modes import OriginalModes

if TYPE_CHECKING:  # the copilot pulls in torch; the protocol and the analysis must not
    from study_server.copilot.agent import Copilot


class BonusSettler(Protocol):
    """Where deferred bonuses are computed in another process (live play's
    ``server.bonus_pool.BonusPool``); copilot/ names only what it calls."""

    def settle(
        self, bonus: EmpowermentBonus, env: AveLunarLander, snaps: Sequence[Snapshot]
    ) -> list[float]: ...


@dataclass(frozen=True)
class ControlSpec:
    """How a condition shares control with its copilot and rewards it: the one place that says
    whether an empowerment bonus is computed."""

    alpha: float
    """Pilot tolerance of control sharing while the pilot acts (a key held, or any simulated
    pilot's action)."""
    alpha_idle: float | None = None
    """Pilot tolerance while a human holds no key (None: ``alpha``)."""
    c_emp: float = 0.0
    """Weight of the empowerment bonus in the copilot's reward (0: no bonus is computed)."""
    empowerment: EmpowermentConfig = field(default_factory=EmpowermentConfig)
    """How the bonus is computed (rollouts, horizon, estimator)."""
    original: OriginalModes = field(default_factory=OriginalModes)
    """The original code's behaviours to reproduce (issue 14's ablation; default: none)."""

    def __post_init__(self) -> None:
        for name in ("alpha", "alpha_idle"):
            value = getattr(self, name)
            if value is not None and not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        if not 0.0 <= self.c_emp < float("inf"):
            raise ValueError(f"c_emp must be finite and >= 0, got {self.c_emp}")

    @property
    def uses_bonus(self) -> bool:
        return self.c_emp > 0.0

    def tolerance(self, pilot_active: bool) -> float:
        """The alpha that control sharing uses this step."""
        if pilot_active or self.alpha_idle is None:
            return self.alpha
        return self.alpha_idle

    def bonus(self, seed: int) -> EmpowermentBonus | InPlaceBonus | None:
        """The bonus this spec's copilot is rewarded with (None without one), seeded ``seed``:
        shadow rollouts, or the original's in-place ones (``original.rollouts``)."""
        if not self.uses_bonus:
            return None
        if self.original.in_place:
            restore = self.original.rollouts == "in_place_contacts_restored"
            return InPlaceBonus(self.empowerment, seed, restore_contacts=restore)
        return EmpowermentBonus(self.empowerment, seed)


class Transition(NamedTuple):
    """One replay transition in the copilot's observation; ``done`` = terminated (a timeout still
    bootstraps)."""

    obs: np.ndarray
    action: int
    reward: float
    next_obs: np.ndarray
    done: bool


@dataclass(frozen=True)
class Step:
    """What one step did."""

    t: int  # step within the episode, 0-based
    obs: np.ndarray  # (9,) env observation before the step
    pilot_action: int
    executed_action: int
    copilot_action: int | None  # the copilot's own greedy choice; None without a copilot
    reward: float  # env reward of the step
    emp_bonus: float | None  # raw bonus (before c_emp); None when not computed
    copilot_reward: float | None  # what the copilot trains on; None without a copilot
    next_obs: np.ndarray
    terminated: bool
    truncated: bool
    outcome: str | None  # the env's outcome on the last step, else None

    @property
    def ended(self) -> bool:
        return self.terminated or self.truncated


# Column dtypes of an episode's arrays (the .npz of docs/data-format.md; pose is float32 without
# loss: Box2D is single precision).
DTYPES: dict[str, Any] = {
    "obs": np.float32,
    "next_obs": np.float32,
    "human_action": np.int8,
    "copilot_action": np.int8,  # only with a copilot, as copilot_obs and copilot_reward
    "executed_action": np.int8,
    "reward": np.float32,
    "emp_bonus": np.float32,
    "copilot_reward": np.float32,
    "done": np.bool_,
    "copilot_obs": np.float32,
    "copilot_final_obs": np.float32,
    "keys": np.int8,
    "key_seq": np.int64,
    "client_ms": np.float64,
    "server_t": np.float64,
    "pose": np.float32,
}


# Arrays that hold one value for the whole episode, not one row per step.
PER_EPISODE = ("copilot_final_obs",)


class Columns:
    """Per-step values grown by appending; stacked once at the episode's end."""

    def __init__(self) -> None:
        self.cols: dict[str, list] = {}

    def add(self, **values: Any) -> None:
        for k, v in values.items():
            self.cols.setdefault(k, []).append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=DTYPES.get(k)) for k, v in self.cols.items()}


@dataclass(frozen=True)
class Totals:
    """Sums over an episode's steps, in step order (what both callers report)."""

    env_return: float  # sum of the env's rewards
    copilot_return: float  # sum of the copilot's rewards (bonus included); 0 without a copilot
    bonus_sum: float  # sum of the raw bonuses computed
    overrides: int  # steps whose executed action was not the pilot's


class Episode:
    """Steps one episode of ``env`` from ``obs`` (what its reset returned); see the module
    docstring. ``copilot=None`` executes the pilot's actions (``spec`` is then not needed).
    ``keep_history``: the copilot's pilot-action history goes on from the previous episode (the
    original's training); None: as ``spec.original.history_reset`` says (cleared by default)."""

    def __init__(
        self,
        env: AveLunarLander,
        obs: np.ndarray,
        copilot: Copilot | None = None,
        spec: ControlSpec | None = None,
        bonus: EmpowermentBonus | InPlaceBonus | None = None,
        keep_history: bool | None = None,
        defer_bonus: bool = False,
    ):
        if copilot is not None and spec is None:
            raise ValueError("a copilot needs its ControlSpec")
        uses_bonus = spec is not None and spec.uses_bonus
        if uses_bonus != (bonus is not None):
            raise ValueError("pass the bonus that spec.bonus(seed) makes (and only then)")
        self.env, self.copilot, self.spec, self.bonus = env, copilot, spec, bonus
        self.obs = obs
        self.t = 0
        self.ended = False
        self.columns = Columns()
        self._final: np.ndarray | None = None
        self._handed = 0  # transitions already returned by new_transitions
        self.info: dict = {}  # the env's info of the last step
        # ORIGINAL MODE (OriginalModes.timeouts = "terminal"): a timeout is stored as done.
        self._done_on_timeout = spec is not None and spec.original.terminal_timeouts
        if keep_history is None:
            keep_history = spec is not None and not spec.original.history_reset
        # In-place rollouts (ORIGINAL MODE) run inside env.step itself: there is nothing to defer.
        self.defer_bonus = defer_bonus and not isinstance(bonus, InPlaceBonus)
        self._deferred: list[tuple[int, Snapshot]] = []  # (step, state) of bonuses not yet computed
        if copilot is not None:
            copilot.reset_episode(clear_history=not keep_history)
        if bonus is not None:
            bonus.start_episode(env)

    def step(
        self, pilot_action: int, pilot_active: bool = True, history_action: int | None = None
    ) -> Step:
        """One env step with ``pilot_action`` for the current observation; ``history_action``
        goes into the copilot's history in its place (ORIGINAL MODE: the env's own query in the
        original's training, ``OriginalModes.history_source``)."""
        if self.ended:
            raise RuntimeError("the episode has ended")
        obs, copilot, spec = self.obs, self.copilot, self.spec
        pilot_action = int(pilot_action)
        if copilot is not None:
            assert spec is not None
            alpha = spec.tolerance(pilot_active)
            executed = int(copilot.act(obs, pilot_action, alpha, history_action))
            greedy: int | None = int(np.argmax(copilot.last_q))
        else:
            executed, greedy = pilot_action, None
        next_obs, reward, terminated, truncated, info = self.env.step(executed)
        ended = bool(terminated or truncated)
        bonus = copilot_reward = None
        if self.bonus is not None and not ended and self.defer_bonus:
            self._deferred.append((self.t, self.env.snapshot()))  # settle_bonus computes it
        elif self.bonus is not None and not ended:
            bonus = float(self.bonus(self.env))
        if copilot is not None and not self._deferred_at(self.t):
            assert spec is not None
            copilot_reward = reward + spec.c_emp * (bonus or 0.0)
        step = Step(
            t=self.t, obs=obs, pilot_action=pilot_action, executed_action=executed,
            copilot_action=greedy, reward=float(reward), emp_bonus=bonus,
            copilot_reward=copilot_reward, next_obs=next_obs, terminated=bool(terminated),
            truncated=bool(truncated), outcome=info["outcome"] if ended else None,
        )  # fmt: skip
        self.columns.add(
            obs=obs, next_obs=next_obs, human_action=pilot_action, executed_action=executed,
            reward=reward, done=bool(terminated or (truncated and self._done_on_timeout)),
            emp_bonus=np.nan if bonus is None else bonus,
        )  # fmt: skip
        if copilot is not None:
            self.columns.add(
                copilot_obs=copilot.observation(), copilot_action=greedy,
                copilot_reward=np.nan if copilot_reward is None else copilot_reward,
            )  # fmt: skip
            if ended:
                self._final = copilot.observation_for(next_obs)
        self.obs, self.t, self.ended, self.info = next_obs, self.t + 1, ended, info
        return step

    def _deferred_at(self, t: int) -> bool:
        return bool(self._deferred) and self._deferred[-1][0] == t

    def settle_bonus(self, pool: BonusSettler | None = None) -> int:
        """Compute the deferred bonuses (``defer_bonus``) into the columns; returns how many.

        The same calls on the same states in the same order as ``step`` would have made them
        (``EmpowermentBonus.from_snapshot`` on this env's terrain, one RNG draw each), and the
        same sum for the copilot's reward, so the columns are bit for bit those of an episode
        that computed each bonus in its step. ``pool`` makes those calls in its child process
        (live play: ``server.bonus_pool``), the same calls."""
        cols, spec, bonus = self.columns.cols, self.spec, self.bonus
        snaps = [snap for _, snap in self._deferred]
        if not snaps:
            return 0
        assert isinstance(bonus, EmpowermentBonus) and spec is not None
        if pool is not None:
            values = pool.settle(bonus, self.env, snaps)
        else:
            values = [float(bonus.from_snapshot(self.env, snap)) for snap in snaps]
        for (t, _), b in zip(self._deferred, values, strict=True):
            cols["emp_bonus"][t] = b
            if "copilot_reward" in cols:
                cols["copilot_reward"][t] = cols["reward"][t] + spec.c_emp * (b or 0.0)
        n, self._deferred = len(self._deferred), []
        return n

    @property
    def unsettled(self) -> int:
        """Bonuses deferred and not computed yet (their columns hold NaN)."""
        return len(self._deferred)

    def arrays(self) -> dict[str, np.ndarray]:
        """The episode's columns so far (with ``copilot_final_obs`` once it has ended); bonuses
        deferred and not settled are NaN in ``emp_bonus`` and ``copilot_reward``."""
        out = self.columns.arrays() if self.t else {}
        if self._final is not None:
            out["copilot_final_obs"] = np.asarray(self._final, dtype=np.float32)
        return out

    def totals(self) -> Totals:
        """The episode's sums so far, from its columns (added in step order, as a running sum
        would: the figures do not depend on how a Python version implements ``sum``)."""
        cols = self.columns.cols
        env_return = copilot_return = bonus_sum = 0.0
        for r in cols.get("reward", ()):
            env_return += r
        for r in cols.get("copilot_reward", ()):
            copilot_return += r
        for b in cols.get("emp_bonus", ()):
            if not np.isnan(b):
                bonus_sum += b
        executed, pilot = cols.get("executed_action", ()), cols.get("human_action", ())
        overrides = sum(a != p for a, p in zip(executed, pilot, strict=True))
        return Totals(env_return, copilot_return, bonus_sum, overrides)

    def new_transitions(self) -> list[Transition]:
        """The copilot's transitions completed since the last call (training adds them to its
        replay buffer step by step)."""
        cols = self.columns.cols
        if self._deferred:
            raise RuntimeError("the episode's bonuses are deferred: settle_bonus() first")
        if self.copilot is None or "copilot_obs" not in cols:
            return []
        complete = self.t if self.ended else self.t - 1
        out = [_transition(cols, self._final, t) for t in range(self._handed, complete)]
        self._handed = max(self._handed, complete)
        return out


def _transition(cols: Mapping[str, Sequence], final: np.ndarray | None, t: int) -> Transition:
    obs = cols["copilot_obs"]
    nxt = obs[t + 1] if t + 1 < len(obs) else final
    if nxt is None:
        raise ValueError(f"step {t} is the last one and the episode has no copilot_final_obs")
    return Transition(
        obs[t], int(cols["executed_action"][t]), float(cols["copilot_reward"][t]), nxt,
        bool(cols["done"][t]),
    )  # fmt: skip


def transitions(arrays: Mapping[str, np.ndarray]) -> list[Transition]:
    """The copilot's transitions held by an episode's arrays (live, or read from its ``.npz``).

    Episodes recorded before ``copilot_final_obs`` was kept get it from the copilot's own
    ``CopilotObservation.with_env_obs`` (the last observation's history, the final env obs).
    """
    if "copilot_obs" not in arrays or len(arrays["copilot_obs"]) == 0:
        return []
    final = arrays.get("copilot_final_obs")
    if final is None:
        from study_server.copilot.observation import CopilotObservation

        final = CopilotObservation.with_env_obs(arrays["copilot_obs"][-1], arrays["next_obs"][-1])
    return [_transition(arrays, final, t) for t in range(len(arrays["copilot_obs"]))]
