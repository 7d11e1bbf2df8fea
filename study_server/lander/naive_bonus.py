"""FLAWED ORIGINAL APPROACH, for the benchmark only (``study-server bench sim``): the empowerment
rollouts run on the live game and its bodies restored in place, as the original code did
(``docs/empowerment.md``, "Naive approach"). Never used to train or play: the clean bonus is
``lander.empowerment.EmpowermentBonus`` on a shadow env."""

from __future__ import annotations

from typing import Literal

import numpy as np
from gymnasium.envs.box2d.lunar_lander import LunarLander as GymnasiumLunarLander

from study_server.lander.empowerment import EmpowermentConfig, estimate
from study_server.lander.env import N_ACTIONS, PAD_Y, AveLunarLander, action_to_engines


class _GymnasiumStepOnLiveWorld(GymnasiumLunarLander):
    """gymnasium's own ``LunarLander.step`` (continuous engines) acting on the game's live world.

    This is how the original code stepped its rollouts: a copy of gymnasium's continuous
    LunarLander, engines commanded with the (main, side) pair of each discrete action. Bodies,
    world, RNG and the crash flag are the game env's, so the cost measured is gymnasium's step on
    the same states. It skips ``LunarLander.__init__`` on purpose: that would build a world of its
    own.
    """

    def __init__(self, env: AveLunarLander):
        self._env = env
        self.continuous, self.enable_wind, self.render_mode = True, False, None
        self.particles, self.prev_shaping, self.helipad_y = [], None, PAD_Y

    world = property(lambda self: self._env.world)
    lander = property(lambda self: self._env.lander)
    legs = property(lambda self: self._env.legs)
    np_random = property(lambda self: self._env.np_random)
    game_over = property(
        lambda self: self._env.game_over, lambda self, v: setattr(self._env, "game_over", v)
    )


_ENGINES = [np.array(action_to_engines(a), dtype=np.float64) for a in range(N_ACTIONS)]


def naive_bonus(
    env: AveLunarLander,
    config: EmpowermentConfig,
    rng: np.random.Generator,
    step: Literal["gymnasium", "env"] = "gymnasium",
) -> float:
    """FLAWED ORIGINAL APPROACH, for the benchmark only: roll out on the live env and restore it.

    Rollouts run on the game's own world, then the bodies (and the step counters) are restored in
    place, as the original code did. ``step="gymnasium"`` steps with gymnasium's own
    ``LunarLander.step`` (the original's code path); ``step="env"`` with our leaner
    ``AveLunarLander.step``. Either draws the env's RNG for the engine dispersion and leaves
    Box2D's hidden contact and warm-start state changed, so the game does not continue as it
    would have: never use it to train or play.
    """
    snap = env.snapshot()
    counters = (env.steps, env._landed_steps, env._prev_shaping)
    if step == "gymnasium":
        stock = _GymnasiumStepOnLiveWorld(env)

        def do(a: int):
            return stock.step(_ENGINES[a])
    else:
        do = env.step
    final = np.empty((config.n_rollouts, 2))
    for i in range(config.n_rollouts):
        env.restore(snap)
        env.steps, env._landed_steps, env._prev_shaping = counters
        for _ in range(config.horizon):
            obs, _, terminated, truncated, _ = do(int(rng.integers(N_ACTIONS)))
            if terminated or truncated or abs(obs[0]) >= 1.0:
                break
        final[i] = obs[:2]
    env.restore(snap)
    env.steps, env._landed_steps, env._prev_shaping = counters
    return estimate(final, config.estimator)
