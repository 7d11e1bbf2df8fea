"""ORIGINAL MODE: the original code's empowerment rollouts on the live world (issue 14's ablation).

The clean bonus (``lander.empowerment.EmpowermentBonus``) rolls out on a shadow env and leaves
the game untouched. The original (Du et al. 2020, github.com/yuqingd/ave at ``bae5961``,
``empowerment_lander/envs/lunar_lander_emp.py``, cited ``:LINE`` here) rolled out on the game's
own world, inside the game's step, and put back only part of the state. ``InPlaceBonus``
reproduces that on this project's env, in the original's order:

1. It runs inside ``AveLunarLander.step`` (the env's ``before_outcome`` hook): after the step's
   physics, observation and shaping, before the crash / off-screen / at-site / asleep / timeout
   tests (``:378-393``). The step returns the observation made before the rollouts (``:343``).
   It also runs once at the episode start (``start_episode``), because the original's ``reset``
   ends with a full step (``:269``, ``return self.step(1)[0]``), bonus included.
2. Saved, in this order (``:493-511``): the lander's position (two floats), angular velocity,
   linear velocity (two floats), angle; each leg's position and ``joint`` attribute, in
   ``env.legs`` order; then the step counter, ``prev_shaping``, ``game_over`` and the at-site
   counter. (The original also saved the particles' positions; this env has no particles,
   which collide with the ground only and never with the lander.)
3. Per rollout (``:513-522``): up to T times an action from this object's generator (the
   original's ``self.action_space.sample()``, the action space's own RNG), then the env's full
   ``step`` with the hook off (the original's ``fake_step``): two dispersion draws from the
   game's RNG, the engines, ``world.Step`` with the stock iterations, the counters, the outcome
   test; a rollout ends on any outcome (``done``, ``:519-520``), success, sleep and timeout
   included. Its final state is that step's float32 observation (``:522``).
4. After each rollout, in this order (``:524-538``): ``leg.position = pos`` then ``leg.joint =
   joint`` per leg, then ``lander.position``, ``.angularVelocity``, ``.linearVelocity``,
   ``.angle``, then the counters. Each is pybox2d's own property setter, as in the original:
   ``position`` keeps the body's current angle (``SetTransform(pos, angle)``), so a leg gets its
   saved position with the rollout's last angle; a velocity setter wakes the body when the value
   is non-zero. The next rollout starts from what this restore left, not from the saved state.
5. ``np.var`` of the N x 2 final (x, y) (``:542-543``; the ``trace`` estimator, not the
   original's, is available as everywhere).

Left as the rollouts made them, as in the original: the legs' angles and velocities, their
``ground_contact`` flags (set by the contact listener during the rollouts), Box2D's contacts,
warm-start impulses and sleep timers, the bodies' awake flags, and both generators.
``restore_contacts`` (the ``in_place_contacts_restored`` mode) additionally puts the two
``ground_contact`` flags back after each rollout, to separate their effect from the rest.

This project's own measurement is kept true: the env's ``info["landed"]`` counter (the success
rule on the contacts of the step's own physics) is saved and put back, so evaluation can count
the original's "successes" that were not landings.
"""

from __future__ import annotations

import numpy as np

from study_server.lander.empowerment import EmpowermentConfig
from study_server.lander.env import N_ACTIONS, AveLunarLander


class InPlaceBonus:
    """The original's bonus: rollouts on the live env, partial restore (module docstring).

    The same interface as ``EmpowermentBonus`` where an ``Episode`` uses it: ``start_episode(env)``
    right after the reset, then ``self(env)`` after a step returns the bonus that step computed.
    ``seed`` seeds the rollouts' actions; their engine dispersion comes from the game's RNG.
    """

    def __init__(self, config: EmpowermentConfig, seed: int, restore_contacts: bool = False):
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.restore_contacts = restore_contacts
        self.value: float | None = None
        self.calls = 0  # bonuses computed (one per real step and one per episode start)

    def start_episode(self, env: AveLunarLander) -> None:
        """Hook into ``env``'s step and compute the bonus of the reset's state (the original's
        reset is a step with a bonus; its value is not used)."""
        env.before_outcome = self._in_step
        self.value = None
        self.compute(env)

    def __call__(self, env: AveLunarLander) -> float:
        """The bonus computed inside ``env``'s last step."""
        if self.value is None:
            raise RuntimeError("no step has computed an in-place bonus yet")
        return self.value

    def _in_step(self, env: AveLunarLander) -> None:
        self.value = self.compute(env)

    def compute(self, env: AveLunarLander) -> float:
        """Roll out on ``env`` itself and restore part of it, as the original did."""
        hook, env.before_outcome = env.before_outcome, None  # the original's fake_step = True
        try:
            return self._rollouts(env)
        finally:
            env.before_outcome = hook

    def _rollouts(self, env: AveLunarLander) -> float:
        n, horizon = self.config.n_rollouts, self.config.horizon
        lander, legs = env.lander, env.legs
        x = np.zeros((n, len(env.observation_space.low)))
        lander_pos = (lander.position.x, lander.position.y)
        lander_ang_vel = lander.angularVelocity
        lander_lin_vel = (lander.linearVelocity.x, lander.linearVelocity.y)
        lander_angle = lander.angle
        leg_pos = [(leg.position.x, leg.position.y) for leg in legs]
        leg_joint = [leg.joint for leg in legs]
        steps, shaping, game_over = env.steps, env._prev_shaping, env.game_over
        at_site = env._landed_steps
        contacts = [leg.ground_contact for leg in legs]
        physics_landed = env._physics_landed_steps  # ours, not the original's: kept true
        for i in range(n):
            for _ in range(horizon):
                obs, _, terminated, truncated, _ = env.step(int(self.rng.integers(N_ACTIONS)))
                if terminated or truncated:
                    break
            x[i, :] = obs
            for pos, joint, leg in zip(leg_pos, leg_joint, legs, strict=True):
                leg.position = pos
                leg.joint = joint
            lander.position = lander_pos
            lander.angularVelocity = lander_ang_vel
            lander.linearVelocity = lander_lin_vel
            lander.angle = lander_angle
            env.steps, env._prev_shaping, env.game_over = steps, shaping, game_over
            env._landed_steps = at_site
            if self.restore_contacts:
                for leg, contact in zip(legs, contacts, strict=True):
                    leg.ground_contact = contact
            env._physics_landed_steps = physics_landed
        self.calls += 1
        final = x[:, :2]
        if self.config.estimator == "trace":
            return float(np.var(final, axis=0).sum())
        return float(np.var(final))
