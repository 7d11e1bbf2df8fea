"""The numbers the paper reports that our commands print beside their own results.

Du, Tiomkin, Kıcıman, Polani, Abbeel and Dragan (2020), *AvE: Assistance via Empowerment*,
NeurIPS 2020. Every value is the paper's as printed (its tables, or its text where noted);
``gridworld``, ``simulate`` and ``analyze`` import them from here and nowhere else.

Standard library only: the analysis imports this module and must not load torch.
"""

from __future__ import annotations

from dataclasses import dataclass

# ------------------------------------------------------------------ Table 1 (section 4.1)


@dataclass(frozen=True)
class GridworldCell:
    """One assistant with one goal set in one scenario of Table 1."""

    success_pct: int
    """Trials where the human reached its goal, in %."""
    mean_steps: float
    """Mean steps to the goal over the successful trials (the paper's code: its loop index)."""


# Table 1, "Human in Corner" (top) and "Human in Center" (bottom), 100 trials each. Keys are
# (assistant, goal set) as `study-server gridworld` names its rows: LG/SG = large/small goal set,
# NG = no goal set. The centred proxy is ours and not in the paper.
GRIDWORLD: dict[str, dict[tuple[str, str], GridworldCell]] = {
    "corner": {
        ("GI (known)", "LG"): GridworldCell(90, 4.35),
        ("GI (known)", "SG"): GridworldCell(100, 4.35),
        ("GI (unknown)", "LG"): GridworldCell(90, 4.35),
        ("GI (unknown)", "SG"): GridworldCell(92, 4.51),
        ("Empowerment", "NG"): GridworldCell(100, 5.24),
        ("Empowerment proxy", "NG"): GridworldCell(99, 8.79),
        ("Oracle", "NG"): GridworldCell(100, 4.1),
    },
    "centre": {
        ("GI (known)", "LG"): GridworldCell(50, 2.27),
        ("GI (known)", "SG"): GridworldCell(100, 2.57),
        ("GI (unknown)", "LG"): GridworldCell(50, 2.27),
        ("GI (unknown)", "SG"): GridworldCell(55, 3.3),
        ("Empowerment", "NG"): GridworldCell(100, 4.8),
        ("Empowerment proxy", "NG"): GridworldCell(100, 6.71),
        ("Oracle", "NG"): GridworldCell(100, 1.91),
    },
}

# ------------------------------------------------------------------ Table 2 (section 4.2)


@dataclass(frozen=True)
class SimulationCell:
    """One simulated pilot's column of Table 2: success % of 100 episodes, mean of 10 seeds."""

    alone: float
    """Row "No Copilot"."""
    noemp: float | None
    """Row "No Empowerment (Baseline)": a copilot trained without the bonus (none for Full)."""
    emp: float | None
    """Row "Empowerment": a copilot trained with the bonus, c_emp = 0.001 (none for Full)."""


# Table 2 ("Best successful landing percentages for each simulated pilot in 100 episodes,
# averaged across 10 seeds"), keyed by `study-server simulate`'s pilot names.
SIMULATION: dict[str, SimulationCell] = {
    "full": SimulationCell(58.2, None, None),
    "noop": SimulationCell(0.0, 5.9, 9.7),
    "laggy": SimulationCell(11.9, 38.4, 37.3),
    "noisy": SimulationCell(11.6, 8.5, 30.7),
    "sensor": SimulationCell(0.0, 2.8, 10.8),
}


@dataclass(frozen=True)
class SimulationSetup:
    """How the paper's Table 2 was made (section 4.2, "Simulation Experiments")."""

    seeds: int
    """Seeds each cell is averaged over."""
    eval_episodes: int
    """Evaluation episodes per pilot, copilot and seed."""
    train_episodes: int
    """Training episodes per copilot (of at most 1000 steps)."""


SIMULATION_SETUP = SimulationSetup(seeds=10, eval_episodes=100, train_episodes=500)

# ------------------------------------------------------------------ Table 3 (section 4.2)


@dataclass(frozen=True)
class MeanSd:
    """A "mean ± sd" cell."""

    mean: float
    sd: float


@dataclass(frozen=True)
class UserStudySuccess:
    """Table 3: success % per participant, mean ± sd over the 20 participants."""

    noemp: MeanSd
    """Column "No Empowerment"."""
    emp: MeanSd
    """Column "Empowerment"."""
    p: str
    """The paired two-sample t-test's p, as the text of section 4.2 ("User Study") gives it."""
    participants: int
    """Participants recruited (section 4.2, "User Study")."""


USER_STUDY_SUCCESS = UserStudySuccess(
    noemp=MeanSd(17.0, 9.0), emp=MeanSd(33.0, 7.0), p="< 0.0001", participants=20
)

# ------------------------------------------------------------------ Table 4 (section 4.2)


@dataclass(frozen=True)
class SurveyItem:
    """One per-copilot question of Table 4 (7-point Likert scale, 7 = strongly agree)."""

    emp: float
    """Mean answer for the empowerment copilot (column "Emp")."""
    noemp: float
    """Mean answer for the other copilot (column "No-Emp")."""
    p: float
    """Paired two-sample t-test (column "p-value")."""
    p_bonferroni: float
    """Bonferroni-corrected over the seven questions (column "p-value*")."""


# Table 4, top: keyed by the question's wording (protocols reuse the wording, not our ids).
SURVEY: dict[str, SurveyItem] = {
    "I had sufficient control over the lander's movement.": SurveyItem(4.7, 3.6, 0.025, 0.175),
    "The copilot often overrode useful controls from me.": SurveyItem(4.5, 5.35, 0.053, 0.371),
    "The copilot did not provide enough assistance.": SurveyItem(3.0, 3.45, 0.14, 0.98),
    "The copilot provided too much assistance.": SurveyItem(3.15, 3.95, 0.12, 0.84),
    "The quality of the copilot improved over time.": SurveyItem(6.25, 5.75, 0.096, 0.672),
    "The copilot's actions made parts of the task easier.": SurveyItem(6.4, 5.55, 0.001, 0.007),
    "The copilot's assistance increased my performance at the task.": SurveyItem(
        6.4, 5.6, 0.032, 0.21
    ),
}


@dataclass(frozen=True)
class ComparisonItems:
    """Table 4, bottom: the two comparison questions, reported as one row."""

    alpha: float
    """Cronbach's alpha of the pair."""
    mean: float
    """Mean answer (the paper prints "4.9 ± 2")."""
    sd: float
    """Its standard deviation."""
    mode: int
    """The most frequent answer."""


COMPARISON = ComparisonItems(alpha=0.96, mean=4.9, sd=2.0, mode=7)
