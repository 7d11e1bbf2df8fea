"""``OriginalModes``: the original code's departures from the paper, as named switches.

Issue 14 asks how much of the paper's Table 2 each behaviour of the original code (Du et al.,
NeurIPS 2020, github.com/yuqingd/ave) carries. Each field below brings one of them back; the
defaults are this project's clean behaviour, so ``OriginalModes()`` changes nothing and every
result made before the switches existed is reproduced bit for bit (on the same kind of CPU:
``copilot/dqn.py``). ``docs/paper.md`` ("What the
original code did differently") has the line-by-line reading each field cites, as
``ave:PATH:LINE`` relative to ``empowerment_lander/`` at commit ``bae5961``.

Where each switch acts:

- ``rollouts``: ``ControlSpec.bonus`` (``copilot.episode``) makes the in-place bonus of
  ``lander.in_place`` instead of the shadow one; only where a bonus is computed (``c_emp > 0``).
- ``pilot_queries_per_step``: ``train.run_copilot_episode``, with a copilot only (the original
  ran pilots alone on an env without ``pilot_policy``: one query per step).
- ``timeouts``: the ``done`` column of ``copilot.episode.Episode`` (what training bootstraps
  through), and in simulation (``copilot.train``) the env's step limit.
- ``history_reset``: the copilot's history between training episodes, and the Laggy pilot's
  memory between all episodes.
- ``full_pilot_epsilon``: the full pilot under every simulated pilot (``copilot.full_pilot``),
  in training, evaluation and the pilots alone.
- ``selection``: which weights a pretraining keeps (``copilot.step_selection``, from
  ``PretrainConfig.train``); pretraining only.
- ``history_source``: what the newest slot of the copilot's history holds in pretraining
  (``train.run_copilot_episode`` with ``learn``); evaluations always hold the submitted action.
- ``budget``: how long a pretraining runs (``PretrainConfig.train``).

Training records the switches in its manifest (``config.original``), so they enter the sweep's
cache key; a study protocol may set them only with ``[original] allow = true``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

ROLLOUTS = ("shadow", "in_place_original", "in_place_contacts_restored")
TIMEOUTS = ("truncate", "terminal")
QUERIES = (1, 2)
SELECTIONS = ("configured", "mean_step_reward")
HISTORY_SOURCES = ("submitted", "env_query")
BUDGETS = ("episodes", "env_steps")


@dataclass(frozen=True)
class OriginalModes:
    """Which of the original code's behaviours to reproduce (the defaults: none)."""

    rollouts: Literal["shadow", "in_place_original", "in_place_contacts_restored"] = "shadow"
    """Where the empowerment rollouts run. shadow: on a copy, the game untouched (clean).
    in_place_original: on the live world inside the env's step, after its physics and before its
    success / at-rest test, restoring only lander pose and velocity, leg positions, step counter,
    shaping, game_over and the at-site counter (ave:envs/lunar_lander_emp.py:378-382, 479-551),
    so leg angles and velocities, the legs' ground_contact flags, Box2D's contacts and sleep
    state and the env's RNG stay as the rollouts left them. in_place_contacts_restored: the same,
    plus the legs' ground_contact flags put back after each rollout."""
    pilot_queries_per_step: Literal[1, 2] = 1
    """Pilot queries per step with a copilot. 1: once (clean). 2: as the original, once for the
    env's history (ave:envs/lunar_lander_emp.py:426) and once for control sharing
    (ave:policies/co_pilot.py:222 in training, :352 in evaluation), the first answer discarded: a
    Laggy pilot then draws its lag twice per executed action (repeat probability about
    0.85^2). Pilots alone are queried once either way (ave:run_scripts/train_copilot.py:113,
    127-130). The original's training history held the first answer (docs/paper.md, item 4):
    history_source = env_query; by default the history holds the submitted one."""
    timeouts: Literal["truncate", "terminal"] = "truncate"
    """truncate: a timeout is a truncation that training bootstraps through (clean). terminal:
    stored with done = 1 as the original (ave:envs/lunar_lander_emp.py:393,
    ave:policies/co_pilot.py:238); in simulation the episode also times out one step earlier,
    after max_steps - 1 agent steps, because the original's counter counts reset's own step
    (ave:envs/lunar_lander_emp.py:174,269,356). Live sessions keep the protocol's max_steps."""
    history_reset: bool = True
    """True: the copilot's 20-action history and the Laggy pilot's last action are cleared at
    each episode start (clean). False: as the original, the env's history is never cleared
    between training episodes (ave:envs/lunar_lander_emp.py:123, reset at :168-269 does not touch
    it; frozen evaluations zeroed their own, ave:run_scripts/train_copilot.py:77), and Laggy's
    last_laggy_pilot_act is never reset (ave:policies/laggy_pilot.py:7,16-19)."""
    full_pilot_epsilon: float = 0.0
    """The full pilot's chance, at each query, of a uniform random action instead of its greedy
    one (drawn from its own generator, seeded from the episode's pilot seed). 0: greedy (clean).
    0.02: as the original, whose simulated pilots called baselines' ``act`` with the exploration
    epsilon stored in the restored checkpoint (ave:policies/laggy_pilot.py:17,
    ave:policies/noisy_pilot.py:16, ave:policies/full_pilot.py:29; baselines
    deepq/build_graph.py:188-197), 0.02 for a checkpoint kept after the exploration phase
    (docs/paper.md item 8)."""
    selection: Literal["configured", "mean_step_reward"] = "configured"
    """Which weights a pretraining keeps. configured: as its own settings say (the best of
    --eval-every's frozen evaluations on the clean game, or the last weights; clean).
    mean_step_reward: the original's (ave:policies/co_pilot.py:241,244,271,277,289-301): every
    --checkpoint-every (10,000) env steps t past the first 1,000 (t > learning_starts), the
    weights are kept when round(mean of the last 100 entries of the per-step reward list, 1)
    beats the best so far; an entry is one step's reward, bonus included, and each episode end
    adds a 0 entry; the kept weights are restored at the end (the last weights if no check
    passed). --eval-every's evaluations, if any, still run and are recorded, but select
    nothing."""
    history_source: Literal["submitted", "env_query"] = "submitted"
    """What the newest slot of the copilot's history holds in pretraining. submitted: the action
    the pilot gave control sharing (clean). env_query: as the original's training, the env's own
    query of the pilot at the same state, drawn separately just before the submitted one
    (ave:envs/lunar_lander_emp.py:426-428, ave:policies/co_pilot.py:215,222; docs/paper.md item
    4): the first of the two queries of pilot_queries_per_step = 2, which it needs. Every older
    slot is such a query too. Evaluations hold the submitted actions either way
    (ave:policies/co_pilot.py:352-357)."""
    budget: Literal["episodes", "env_steps"] = "episodes"
    """How long a pretraining runs. episodes: --episodes episodes (clean; --steps, if set, stops
    after the episode that reaches it). env_steps: as the original, exactly --episodes x
    --max-steps env steps (500 x 1000 = 500,000; ave:run_scripts/train_copilot.py:110-115,159,
    ave:policies/co_pilot.py:214), or exactly --steps if set, the last episode cut where the
    budget ends (recorded with the outcome "budget_end")."""

    def __post_init__(self) -> None:
        if self.rollouts not in ROLLOUTS:
            raise ValueError(f"rollouts must be one of {ROLLOUTS}, got {self.rollouts!r}")
        if self.pilot_queries_per_step not in QUERIES or isinstance(
            self.pilot_queries_per_step, bool
        ):
            raise ValueError(
                f"pilot_queries_per_step must be 1 or 2, got {self.pilot_queries_per_step!r}"
            )
        if self.timeouts not in TIMEOUTS:
            raise ValueError(f"timeouts must be one of {TIMEOUTS}, got {self.timeouts!r}")
        if not isinstance(self.history_reset, bool):
            raise ValueError(f"history_reset must be a boolean, got {self.history_reset!r}")
        eps = self.full_pilot_epsilon
        if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not 0.0 <= eps <= 1.0:
            raise ValueError(f"full_pilot_epsilon must be a number in [0, 1], got {eps!r}")
        for name, allowed in (
            ("selection", SELECTIONS), ("history_source", HISTORY_SOURCES), ("budget", BUDGETS),
        ):  # fmt: skip
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.history_source == "env_query" and self.pilot_queries_per_step != 2:
            raise ValueError(
                "history_source = env_query needs pilot_queries_per_step = 2 (the env's query is "
                "the first of the original's two)"
            )

    @property
    def is_clean(self) -> bool:
        """No original behaviour switched on."""
        return self == OriginalModes()

    @property
    def in_place(self) -> bool:
        return self.rollouts != "shadow"

    @property
    def terminal_timeouts(self) -> bool:
        return self.timeouts == "terminal"

    @property
    def step_reward_selection(self) -> bool:
        return self.selection == "mean_step_reward"

    @property
    def env_step_budget(self) -> bool:
        return self.budget == "env_steps"

    def step_limit(self, max_steps: int) -> int:
        """The env's step limit in simulation for an episode limit of ``max_steps``."""
        return max_steps - 1 if self.terminal_timeouts and max_steps > 1 else max_steps

    def changed(self) -> dict:
        """The switches that differ from the clean defaults, by name."""
        clean = asdict(OriginalModes())
        return {k: v for k, v in asdict(self).items() if v != clean[k]}

    def tag(self, with_rollouts: bool = True) -> str:
        """A file-name tag of the changed switches ("" when clean), e.g. ``in_place_original-q2``;
        ``with_rollouts=False`` leaves the rollouts out (a training without a bonus)."""
        parts = []
        if with_rollouts and self.in_place:
            parts.append(self.rollouts)
        if self.pilot_queries_per_step != 1:
            parts.append(f"q{self.pilot_queries_per_step}")
        if self.terminal_timeouts:
            parts.append("terminal")
        if not self.history_reset:
            parts.append("keep_history")
        if self.full_pilot_epsilon:
            parts.append(f"eps{self.full_pilot_epsilon:g}")
        if self.step_reward_selection:
            parts.append("stepmean")
        if self.history_source != "submitted":
            parts.append("envq")
        if self.env_step_budget:
            parts.append("stepbudget")
        return "-".join(parts)

    def label(self) -> str:
        """A short name for tables and file names: "clean" or the changed switches."""
        changed = self.changed()
        if not changed:
            return "clean"
        return "+".join(f"{k}={v}" for k, v in changed.items())


EVERY_SWITCH = OriginalModes(
    rollouts="in_place_original",
    pilot_queries_per_step=2,
    timeouts="terminal",
    history_reset=False,
    full_pilot_epsilon=0.02,
    selection="mean_step_reward",
    history_source="env_query",
    budget="env_steps",
)
"""The original pipeline all at once (issue 29): every behaviour above as the original code ran
it, the full pilot acting epsilon-greedy at the original's 0.02 (``docs/paper.md``, item 8)."""
