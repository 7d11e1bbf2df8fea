"""``OriginalModes``: the original code's departures from the paper, as named switches.

Issue 14 asks how much of the paper's Table 2 each behaviour of the original code (Du et al.,
NeurIPS 2020, github.com/yuqingd/ave) carries. Each field below brings one of them back; the
defaults are this project's clean behaviour, so ``OriginalModes()`` changes nothing and every
result made before the switches existed is reproduced bit for bit. ``docs/paper.md`` ("What the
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

Training records the switches in its manifest (``config.original``), so they enter the sweep's
cache key; a study protocol may set them only with ``[original] allow = true``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

ROLLOUTS = ("shadow", "in_place_original", "in_place_contacts_restored")
TIMEOUTS = ("truncate", "terminal")
QUERIES = (1, 2)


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
    127-130). The original's training history held the first answer (docs/paper.md, item 4);
    here the history holds the submitted one in both settings."""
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
        return "-".join(parts)

    def label(self) -> str:
        """A short name for tables and file names: "clean" or the changed switches."""
        changed = self.changed()
        if not changed:
            return "clean"
        return "+".join(f"{k}={v}" for k, v in changed.items())
