"""The protocol's upper bounds: each ``Limit`` says which keys it bounds and what it protects
(shown in errors and in ``--help`` through ``checks_help``)."""

from __future__ import annotations

from typing import NamedTuple

from study_server.copilot.observation import COPILOT_OBS_DIM
from study_server.lander.env import N_ACTIONS, VELOCITY_ITERATIONS


class Limit(NamedTuple):
    """An upper bound on a protocol number and what it protects (shown in errors and --help)."""

    keys: str
    value: float
    protects: str
    unit: str = ""


# Each bound is far above the paper's study (25 + 2 x 50 episodes of up to 500 steps, N = 10
# rollouts of T = 5, c_emp = 0.001, a short pause) and below what breaks a session.
MAX_EPISODES = Limit(
    "practice.episodes, condition_block.episodes",
    10_000,
    "a session builds its whole episode plan at start",  # 1e12 was accepted and ate the memory
)
MAX_STEPS = Limit(
    "practice.max_steps, condition_block.max_steps",
    10_000,  # 200 s of play at 50 Hz
    "an episode's steps are held in memory until it ends",
)
MAX_PAUSE_S = Limit("pause_s", 300.0, "participants wait this long on every break screen", "s")
MAX_FINETUNE_BUDGET_S = Limit(
    "conditions.*.finetune_budget_s",
    60.0,  # the study's 2 s budget: 0.83 s measured (`study-server bench`)
    "the break screen waits for the copilot's fine-tune before the next episode",
    "s",
)
MAX_C_EMP = Limit(
    "conditions.*.c_emp",
    10.0,
    "the top of the paper's c_emp sweep, 1e-5 to 10: beyond it the bonus swamps the task reward",
)
# Measured: N x T = 10 x 5 = 50 rollout steps take 0.7 ms per game step on the 2-core study
# machine, i.e. 14 us each; 500 take about 7 ms, a third of a 50 Hz step.
MAX_N_ROLLOUTS = Limit("empowerment.n_rollouts", 100, "rollouts run on every 50 Hz game step")
MAX_HORIZON = Limit("empowerment.horizon", 50, "rollout steps run on every 50 Hz game step")
MAX_ROLLOUT_STEPS = Limit(
    "empowerment.n_rollouts x empowerment.horizon", 500, "the 20 ms of a 50 Hz game step"
)
MAX_VELOCITY_ITERATIONS = Limit(
    "empowerment.settled_velocity_iterations",
    VELOCITY_ITERATIONS,
    "the stock Box2D iterations; more only cost time on every game step",
)
MAX_SCALE = Limit("survey.scale", 11, "the survey page shows one choice per point")
# One limit for every text, in a file (texts.*) or inline (title, survey items and anchors).
MAX_TEXT_BYTES = Limit(
    "texts.*, title, survey.anchors, survey.*.text",
    1_000_000,
    "the page sends each text whole to the participant's browser",
    "bytes",
)
MAX_CHECKPOINT_BYTES = Limit(
    "conditions.*.checkpoint",
    16_000_000,
    "each is read whole at every load; a copilot is 0.2 MB",
    "bytes",
)
MAX_MIN_FREE_MB = Limit(
    "min_free_mb", 1_000_000, "serve refuses to start below it: a floor no lab disk holds", "MB"
)
LIMITS = (
    MAX_EPISODES, MAX_STEPS, MAX_PAUSE_S, MAX_FINETUNE_BUDGET_S, MAX_C_EMP, MAX_N_ROLLOUTS,
    MAX_HORIZON, MAX_ROLLOUT_STEPS, MAX_VELOCITY_ITERATIONS, MAX_SCALE, MAX_TEXT_BYTES,
    MAX_CHECKPOINT_BYTES, MAX_MIN_FREE_MB,
)  # fmt: skip


def checks_help() -> str:
    """What loading a protocol checks, limits included, in one paragraph (for --help)."""
    limits = "; ".join(f"{lim.keys} <= {limit_text(lim)} ({lim.protects})" for lim in LIMITS)
    return (
        "Checked whole before anyone takes part: finite numbers, identifier names (the study's "
        "too), non-empty UTF-8 texts, survey items whose only slots are bare {condition} names "
        "(each survey rendered once with the real labels), "
        f"loadable {COPILOT_OBS_DIM} -> {N_ACTIONS} copilot checkpoints (with the "
        "checkpoint_sha256 given), every file inside the project or the protocol's folder, and "
        f"these limits (study_server/server/protocol/limits.py): {limits}."
    )


def fmt(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def limit_text(lim: Limit) -> str:
    return fmt(lim.value) + (f" {lim.unit}" if lim.unit else "")
