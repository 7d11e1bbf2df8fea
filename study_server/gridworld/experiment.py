"""`study-server gridworld`: the paper's Table 1 (section 4.1), rerun beside the paper's numbers.

For each scenario and trial one goal (and, for the corner, one corner) is drawn, and every
assistant runs on that same draw, so the rows of a scenario are paired. Goal sets per trial:
Large = every cell (unknown: minus the true goal); Small = ``small_set_size`` cells drawn from
those that are neither the start nor the goal (unknown), or the true goal plus all but the last of
them (known). Success % = trials where the human reached its goal within ``max_steps``; mean steps
over the successful trials only, as in the paper.
"""

from __future__ import annotations

import csv
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study_server import paper
from study_server.gridworld.assistants import Empowerment, GoalInference, Oracle
from study_server.gridworld.grid import (
    MAX_STEPS,
    SCENARIOS,
    Cell,
    State,
    draw_goal,
    run_trial,
    scenario_start,
)

# (assistant, goal set) rows of Table 1; LG/SG = large/small goal set, NG = no goal set. The
# paper's numbers (``study_server.paper.GRIDWORLD``) are keyed the same; rows missing there are
# ours alone.
ROWS = (
    ("GI (known)", "LG"),
    ("GI (known)", "SG"),
    ("GI (unknown)", "LG"),
    ("GI (unknown)", "SG"),
    ("Empowerment", "NG"),
    ("Empowerment proxy", "NG"),
    ("Empowerment proxy (centred)", "NG"),
    ("Oracle", "NG"),
)
ESTIMATOR_OF = {
    "Empowerment": "count",
    "Empowerment proxy": "variance",
    "Empowerment proxy (centred)": "centred-variance",
}

SCENARIO_TITLES = {"corner": "Human in corner", "centre": "Human in centre"}


@dataclass(frozen=True)
class Result:
    """One cell of the table: an assistant with a goal set in a scenario."""

    scenario: str
    assistant: str
    goal_set: str
    trials: int
    successes: int
    mean_steps: float  # over successful trials; nan when none succeeded

    @property
    def success_pct(self) -> float:
        return 100.0 * self.successes / self.trials


def goal_sets(
    start: State, goal: Cell, size: int, small: int, rng: np.random.Generator
) -> dict[tuple[str, str], list[Cell]]:
    """The four candidate goal sets of one trial, keyed like ``ROWS``."""
    cells = [(r, c) for r in range(size) for c in range(size)]
    others = [c for c in cells if c not in (goal, start.human)]
    picked = [others[i] for i in rng.permutation(len(others))[:small]]
    return {
        ("GI (known)", "LG"): cells,
        ("GI (unknown)", "LG"): [c for c in cells if c != goal],
        ("GI (known)", "SG"): [goal, *picked[: small - 1]],
        ("GI (unknown)", "SG"): picked,
    }


@dataclass
class GridworldConfig:
    """Rerun the paper's gridworld experiment (Table 1) and write it beside the paper's numbers."""

    trials: int = 100
    """Trials (random goal, and corner) per scenario; every assistant runs on the same draws."""
    seed: int = 0
    """Seed of every draw: scenarios, goal sets, assistants' sampling and tie-breaking."""
    size: int = 5
    """Grid side in cells (the paper's code used 5)."""
    max_steps: int = MAX_STEPS
    """Time steps before a trial counts as failed (paper: 1000)."""
    horizon: int = 10
    """Assistant actions per sampled sequence for empowerment (paper: 10)."""
    n_sequences: int = 1000
    """Sampled action sequences per empowerment estimate (paper: 1000)."""
    beta: float = 2.0
    """Boltzmann rationality of goal inference's human model, per cell of distance."""
    small_set_size: int = 2
    """Goals in the small goal set (paper: two)."""
    original_goal_draw: bool = False
    """Draw goals as the paper's code did (rows, columns 0..size-2; the start cell allowed)."""
    scenarios: tuple[str, ...] = SCENARIOS
    """Scenarios to run: corner, centre."""
    out_md: Path = Path("docs/results/gridworld.md")
    """Markdown table (with the paper's numbers and the settings) written here."""
    out_csv: Path = Path("docs/results/gridworld.csv")
    """CSV of the same table written here."""

    def assistant(self, row: tuple[str, str], goal: Cell, sets: dict, rng: np.random.Generator):
        name, _ = row
        if name.startswith("GI"):
            return GoalInference(sets[row], self.size, self.beta, rng)
        if name == "Oracle":
            return Oracle(goal, self.size)
        return Empowerment(self.size, rng, ESTIMATOR_OF[name], self.horizon, self.n_sequences)

    def run_scenario(self, scenario: str) -> list[Result]:
        k = SCENARIOS.index(scenario)
        steps: dict[tuple[str, str], list[int | None]] = {row: [] for row in ROWS}
        cpu = dict.fromkeys(ROWS, 0.0)
        for trial in range(self.trials):
            draw = np.random.default_rng([self.seed, k, trial])
            start = scenario_start(scenario, self.size, draw)
            goal = draw_goal(start, self.size, draw, self.original_goal_draw)
            sets = goal_sets(start, goal, self.size, self.small_set_size, draw)
            for j, row in enumerate(ROWS):
                rng = np.random.default_rng([self.seed, k, trial, 1 + j])
                a = self.assistant(row, goal, sets, rng)
                t0 = time.process_time()
                result = run_trial(start, goal, self.size, a.observe, a.act, self.max_steps)
                cpu[row] += time.process_time() - t0
                steps[row].append(result.steps)
        for (name, gset), t in cpu.items():
            print(f"  {scenario} {name} {gset}: {t:.1f} s cpu", file=sys.stderr)
        out = []
        for (name, gset), s in steps.items():
            ok = [x for x in s if x is not None]
            mean = float(np.mean(ok)) if ok else float("nan")
            out.append(Result(scenario, name, gset, len(s), len(ok), mean))
        return out

    def run(self) -> None:
        t0 = time.process_time()
        results: list[Result] = []
        for scenario in self.scenarios:
            results += self.run_scenario(scenario)
            print(f"{scenario}: done after {time.process_time() - t0:.0f} s cpu", file=sys.stderr)
        md = self.markdown(results, time.process_time() - t0)
        print(md)
        self.out_md.parent.mkdir(parents=True, exist_ok=True)
        self.out_md.write_text(md)
        self.write_csv(results)
        print(f"wrote {self.out_md} and {self.out_csv}", file=sys.stderr)

    def command(self) -> str:
        """The command line that reruns this configuration (defaults left out)."""
        args = [f"--trials {self.trials}", f"--seed {self.seed}"]
        for k in ("size", "max_steps", "horizon", "n_sequences", "beta", "small_set_size"):
            if getattr(self, k) != getattr(GridworldConfig, k):
                args.append(f"--{k.replace('_', '-')} {getattr(self, k)}")
        if self.original_goal_draw:
            args.append("--original-goal-draw")
        if tuple(self.scenarios) != SCENARIOS:
            args.append("--scenarios " + " ".join(self.scenarios))
        for k in ("out_md", "out_csv"):
            if getattr(self, k) != getattr(GridworldConfig, k):
                args.append(f"--{k.replace('_', '-')} {getattr(self, k)}")
        return "study-server gridworld " + " ".join(args)

    def markdown(self, results: list[Result], seconds: float) -> str:
        lines = [
            "# Gridworld: assistance via empowerment vs goal inference (paper Table 1)",
            "",
            f"Command: `{self.command()}` (seed {self.seed}, {self.trials} trials per scenario,"
            f" {seconds:.0f} s cpu on one core). Grid {self.size} x {self.size}, failure after"
            f" {self.max_steps} steps, empowerment from {self.n_sequences} sequences of horizon"
            f" {self.horizon}, goal inference beta = {self.beta}, small goal set of"
            f" {self.small_set_size}. Goals drawn "
            + (
                "as the paper's code did (rows, columns 0..size-2, start allowed)."
                if self.original_goal_draw
                else "uniformly from every cell but the start."
            ),
            "",
            "Success % over all trials; mean steps to goal over the successful trials. Steps count"
            " the time steps until the human stands on its goal, this one included; the paper's"
            " code counted one fewer (its loop index), so subtract 1 from ours to compare.",
        ]
        for scenario in self.scenarios:
            lines += [
                "",
                f"## {SCENARIO_TITLES[scenario]}",
                "",
                "| assistant | goal set | success % | mean steps | paper success % |"
                " paper mean steps |",
                "|---|---|---:|---:|---:|---:|",
            ]
            for r in results:
                if r.scenario != scenario:
                    continue
                theirs = paper.GRIDWORLD[scenario].get((r.assistant, r.goal_set))
                p_ok, p_steps = (theirs.success_pct, theirs.mean_steps) if theirs else ("-", "-")
                lines.append(
                    f"| {r.assistant} | {r.goal_set} | {r.success_pct:.0f} |"
                    f" {r.mean_steps:.2f} | {p_ok} | {p_steps} |"
                )
        lines += ["", SETUP_NOTES]
        return "\n".join(lines) + "\n"

    def write_csv(self, results: list[Result]) -> None:
        self.out_csv.parent.mkdir(parents=True, exist_ok=True)
        with self.out_csv.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(
                [
                    "scenario",
                    "assistant",
                    "goal_set",
                    "trials",
                    "successes",
                    "success_pct",
                    "mean_steps",
                    "paper_success_pct",
                    "paper_mean_steps",
                    "seed",
                ]
            )
            for r in results:
                theirs = paper.GRIDWORLD[r.scenario].get((r.assistant, r.goal_set))
                p_ok, p_steps = (theirs.success_pct, theirs.mean_steps) if theirs else ("", "")
                w.writerow(
                    [
                        r.scenario,
                        r.assistant,
                        r.goal_set,
                        r.trials,
                        r.successes,
                        f"{r.success_pct:.1f}",
                        f"{r.mean_steps:.3f}",
                        p_ok,
                        p_steps,
                        self.seed,
                    ]
                )


SETUP_NOTES = """\
## Setup, and choices where the paper is silent

The world, the assistants and every choice below are specified in the docstrings of
`study_server/gridworld/grid.py` and `study_server/gridworld/assistants.py`. In short:

- One time step = the greedy human moves (to the free neighbour strictly closer to its goal in
  Euclidean distance, ties left/down/right/up; else it waits), then the assistant moves one block
  to a free neighbouring cell or does nothing. Goals are drawn uniformly from every cell except
  the human's start and may lie under a block (the paper's runs used `--block_goal`). All rows of
  a scenario run on the same draws (goal, corner, goal sets).
- Goal inference: Bayesian belief over its goal set with a Boltzmann-rational likelihood
  `P(next cell | g) ~ exp(-beta * distance(next cell, g))` over waiting and every free
  neighbouring cell; cells the human has stood on are ruled out. It helps toward the most likely
  goal (ties at random): if the greedy human is stuck, it moves the block on the human's
  unobstructed next cell to the free neighbouring cell farthest from that goal. The oracle does
  the same with the true goal. Small goal set: two cells; known = the true goal and one other.
- Empowerment: for each possible action, 1000 random open-loop sequences of 10 assistant actions
  followed by one random human action; empowerment = log2 of the number of distinct final
  (human, set of blocks) states; the action with the highest value is taken, ties at random.
- Empowerment proxy: the paper's Algorithm 1 on the same rollouts, the variance of the flattened
  final-state vectors. "Empowerment proxy (centred)" (ours, not in the paper) centres each
  coordinate over the samples first: flattening pools coordinates with different means, so the
  literal proxy also rewards entities sitting far apart, e.g. blocks pushed into the corners.

Differences from the paper and its code (github.com/yuqingd/ave, `empowerment_gridworld/`):

- Steps: the code reports its loop index, one fewer than our count of time steps.
- Goals: the code's `randint(0, size - 1)` never put the goal in the last row or column and
  allowed the start cell (0 steps); both shorten its mean steps. `--original-goal-draw` draws
  goals that way.
- Goal inference: the code added or subtracted a fixed amount of belief per move, learnt nothing
  while the human waited, and acted on the expected best action over goals. Once a block sat on
  the goal the human waited beside it and the belief never changed: the infinite loop the paper
  describes, also with the true goal in the set. A Boltzmann-rational belief learns from waiting
  (a human waiting beside a block is evidence for the goals behind it), so with the true goal in
  its set goal inference recovers from that loop; without it, the belief settles on the wrong goal
  that best explains waiting and the loop remains.
- Proxy: the code's proxy was the log-variance of the integer codes of the distinct final states,
  not Algorithm 1. Algorithm 1 taken literally parks blocks on corner and edge cells, sometimes on
  the goal; the centred variant avoids that term but is still only a coarse stand-in.
- Empowerment's human move: the code drew it from the assistant's action range (mostly a no-op);
  ours is uniform over the human's own five actions.
"""
