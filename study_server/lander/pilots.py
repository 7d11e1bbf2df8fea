"""Simulated pilots of the AvE / Reddy et al. simulation study, and the human's keyboard pilot.

Every pilot has ``reset(seed)`` (called at each episode start: clears its memory and, given a seed,
reseeds its own numpy Generator; ``keep_memory=True`` keeps the memory, as the original's Laggy
pilot never forgot its last action, ``OriginalModes.history_reset``) and ``act(obs) -> int``
(queried **exactly once per step** with the env's 9-dim observation, pad included: the simulated
humans know the goal, the copilot does not; ``OriginalModes.pilot_queries_per_step = 2`` asks
twice).
No pilot touches global random state.

- ``FullPilot``: greedy argmax of the full-pilot DQN (trained on the solo env; see ``train-pilot``;
  ``study_server.copilot.full_pilot`` loads it from its checkpoint, so this module needs no torch).
- ``LaggyPilot``: with p = 0.85 repeats its previous action, else asks the full pilot.
- ``NoisyPilot``: with p = 0.3 corrupts the full pilot's action: ``a' = (a + 3) % 6`` flips the
  main engine, then ``a'' = 3 * (a' // 3) + (a' + k) % 3`` with k uniform in {1, 2} changes the
  steering too.
- ``NoopPilot``: always 1.
- ``SensorPilot``: ``d = o8 - o0`` (pad x minus lander x); 0 if d < -0.1, 2 if d > 0.1, else 1
  (never the main engine). With the env's action table (0 pushes the lander LEFT, 2 RIGHT; checked
  in ``tests/test_pilots.py``), this steers toward the pad: the original's rule needs no fix.
- ``KeyboardPilot``: maps the held-key mask to an action with ``lander.keys.keys_to_action``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from study_server.lander.env import N_ACTIONS, NOOP, PAD_OBS_INDEX
from study_server.lander.keys import ALL_KEYS, keys_to_action

LAG_P = 0.85
NOISE_P = 0.3
SENSOR_DEADBAND = 0.1
# The full pilot's exploration draws: a stream of their own beside the pilot seed's.
EXPLORATION_STREAM = 1
PILOTS = ("full", "laggy", "noisy", "noop", "sensor")


def noisy_remap(action: int, k: int) -> int:
    """The Noisy pilot's wrong action for ``action`` and ``k`` in {1, 2}."""
    flipped = (action + 3) % N_ACTIONS
    return 3 * (flipped // 3) + (flipped + k) % 3


class Pilot:
    """Base: a seeded Generator and the once-per-step contract."""

    name = "pilot"
    sha256: str | None = None  # the full pilot's checkpoint hash, for pilots built on it

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None, keep_memory: bool = False) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> int:
        raise NotImplementedError


class FullPilot(Pilot):
    """Greedy argmax of the full-pilot Q-network on the 9-dim solo observation; with
    ``epsilon`` > 0, a uniform random action with that chance (``OriginalModes.full_pilot_epsilon``)
    from its own generator, seeded with ``[seed, EXPLORATION_STREAM]`` at each reset, so the
    pilots built on it keep their own streams. At 0 it draws nothing."""

    name = "full"

    def __init__(
        self,
        greedy: Callable[[np.ndarray], int],
        sha256: str | None,
        seed: int = 0,
        epsilon: float = 0.0,
    ):
        super().__init__(seed)
        self.greedy, self.sha256, self.epsilon = greedy, sha256, float(epsilon)
        self.reset(seed)

    def reset(self, seed: int | None = None, keep_memory: bool = False) -> None:
        if seed is not None:
            self.rng = np.random.default_rng([seed, EXPLORATION_STREAM])

    def act(self, obs: np.ndarray) -> int:
        if self.epsilon > 0.0 and self.rng.random() < self.epsilon:
            return int(self.rng.integers(N_ACTIONS))
        return int(self.greedy(obs))


class _DegradedPilot(Pilot):
    """A pilot that degrades the full pilot with chance ``p``; each reset reseeds both."""

    def __init__(self, full: FullPilot, seed: int, p: float):
        super().__init__(seed)
        self.full, self.p = full, p
        self.sha256 = full.sha256

    def reset(self, seed: int | None = None, keep_memory: bool = False) -> None:
        super().reset(seed)
        self.full.reset(seed)


class LaggyPilot(_DegradedPilot):
    """Repeats its previous action with p = 0.85, else asks the full pilot."""

    name = "laggy"

    def __init__(self, full: FullPilot, seed: int = 0, p: float = LAG_P):
        super().__init__(full, seed, p)
        self.prev: int | None = None
        self.n_asked = 0  # how often it asked the full pilot (for tests and logs)

    def reset(self, seed: int | None = None, keep_memory: bool = False) -> None:
        super().reset(seed)
        if not keep_memory:
            self.prev = None  # the first step of an episode has nothing to repeat

    def act(self, obs: np.ndarray) -> int:
        if self.prev is None or self.rng.random() >= self.p:
            self.prev = self.full.act(obs)
            self.n_asked += 1
        return self.prev


class NoisyPilot(_DegradedPilot):
    """With p = 0.3 flips the full pilot's main engine and changes its steering."""

    name = "noisy"

    def __init__(self, full: FullPilot, seed: int = 0, p: float = NOISE_P):
        super().__init__(full, seed, p)

    def act(self, obs: np.ndarray) -> int:
        action = self.full.act(obs)
        if self.rng.random() < self.p:
            action = noisy_remap(action, int(self.rng.integers(1, 3)))
        return action


class NoopPilot(Pilot):
    name = "noop"

    def act(self, obs: np.ndarray) -> int:
        return NOOP


class SensorPilot(Pilot):
    """Steers toward the pad (side engines only) from the lander's and the pad's x."""

    name = "sensor"

    def act(self, obs: np.ndarray) -> int:
        d = float(obs[PAD_OBS_INDEX] - obs[0])
        if d < -SENSOR_DEADBAND:
            return 0  # pad to the left: push left
        if d > SENSOR_DEADBAND:
            return 2  # pad to the right: push right
        return NOOP


class KeyboardPilot(Pilot):
    """The human: ``set_keys(mask)`` from the key events, ``act`` reads the mask held now."""

    name = "keyboard"

    def __init__(self, seed: int = 0):
        super().__init__(seed)
        self.mask = 0

    def reset(self, seed: int | None = None, keep_memory: bool = False) -> None:
        super().reset(seed)
        self.mask = 0

    def set_keys(self, mask: int) -> None:
        self.mask = int(mask) & ALL_KEYS

    @property
    def any_key_held(self) -> bool:
        """The study runs control sharing with alpha = 0 while no key is held."""
        return self.mask != 0

    def act(self, obs: np.ndarray) -> int:
        return keys_to_action(self.mask)


def simulated_pilot(name: str, full: FullPilot | None, seed: int) -> Pilot:
    """A simulated pilot by name (``PILOTS``); ``full``, laggy and noisy are built on ``full``."""
    if name == "noop":
        return NoopPilot(seed)
    if name == "sensor":
        return SensorPilot(seed)
    if name not in ("full", "laggy", "noisy"):
        raise ValueError(f"unknown pilot {name!r}; choose from {PILOTS}")
    if full is None:
        raise ValueError(f"the {name} pilot needs the full pilot")
    if name == "full":
        return full
    return (LaggyPilot if name == "laggy" else NoisyPilot)(full, seed)
