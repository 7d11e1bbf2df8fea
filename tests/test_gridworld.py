"""The gridworld of paper section 4.1: world rules, empowerment counts, assistants, the table."""

from __future__ import annotations

import csv
import itertools
import math

import numpy as np
import pytest
import tyro

from study_server import paper
from study_server.gridworld.assistants import (
    Empowerment,
    GoalInference,
    Oracle,
    Sequences,
    count_empowerment,
    final_states,
    help_toward,
    variance_proxy,
)
from study_server.gridworld.experiment import ROWS, GridworldConfig
from study_server.gridworld.grid import (
    State,
    block_moves,
    centre_start,
    corner_start,
    draw_goal,
    human_step,
    run_trial,
)


def test_greedy_human_moves_closer_waits_when_stuck_and_breaks_ties_in_move_order():
    free = State((2, 2), ())
    assert human_step(free, (0, 0), 5).human == (2, 1)  # left and up tie: left comes first
    assert human_step(free, (4, 2), 5).human == (3, 2)
    trapped = centre_start(5)
    assert human_step(trapped, (0, 0), 5) == trapped
    # Its best cell is blocked but another one still gets it closer: it takes that one.
    s = State((2, 2), ((2, 1),))
    assert human_step(s, (0, 0), 5).human == (1, 2)
    # A free cell that is not closer is no reason to move.
    s = State((0, 2), ((1, 2),))
    assert human_step(s, (4, 2), 5) == s


def test_scenarios_trap_the_human():
    for corner in range(4):
        s = corner_start(5, corner)
        assert len(s.blocks) == 2
        assert all(human_step(s, g, 5) == s for g in itertools.product(range(5), repeat=2))
    s = centre_start(5)
    assert s.human == (2, 2) and sorted(s.blocks) == [(1, 2), (2, 1), (2, 3), (3, 2)]


def test_block_moves_go_to_free_neighbours_only():
    s = corner_start(5, 0)  # human (0, 0), blocks (0, 1) and (1, 0)
    after = {tuple(sorted(m.blocks)) for m in block_moves(s, 5)[1:]}
    assert after == {((0, 2), (1, 0)), ((1, 0), (1, 1)), ((0, 1), (1, 1)), ((0, 1), (2, 0))}


def test_counting_empowerment_of_a_tiny_grid_is_the_hand_count():
    # 2 x 2 grid, human top-left, one block bottom-right, horizon 1. The block ends at (1, 1),
    # (1, 0) or (0, 1); then the human can stay or step into whichever of (0, 1), (1, 0) is
    # free: 3 + 2 + 2 = 7 distinct final states.
    s = State((0, 0), ((1, 1),))
    exact = count_empowerment(final_states([s], Sequences.all(1, 1), 2), 2)
    assert exact[0] == pytest.approx(math.log2(7))
    sampled = Sequences.sample(np.random.default_rng(0), 2000, 1, 1)  # 25 sequences, 2000 draws
    assert count_empowerment(final_states([s], sampled, 2), 2)[0] == pytest.approx(math.log2(7))
    # Horizon 0: only the human's own move, to its cell or one of its two free neighbours.
    assert count_empowerment(final_states([s], Sequences.all(0, 1), 2), 2)[0] == pytest.approx(
        math.log2(3)
    )
    # Both exits blocked: block configurations {(0,1),(1,0)} (human stuck), {(1,1),(1,0)} and
    # {(0,1),(1,1)} (one exit each): 1 + 2 + 2 = 5.
    s = State((0, 0), ((0, 1), (1, 0)))
    exact = count_empowerment(final_states([s], Sequences.all(1, 2), 2), 2)
    assert exact[0] == pytest.approx(math.log2(5))


def test_counting_treats_blocks_as_interchangeable_and_proxy_is_flattened_variance():
    final = np.array([[[[0, 0], [1, 1], [2, 2]], [[0, 0], [2, 2], [1, 1]]]])  # blocks swapped
    assert count_empowerment(final, 3)[0] == 0.0
    assert variance_proxy(final)[0] == pytest.approx(np.var([0, 0, 1, 1, 2, 2]))
    assert variance_proxy(final, centred=True)[0] == 0.0  # no sample differs from the mean


def test_empowerment_prefers_freeing_a_trapped_human():
    # A human walled in by two blocks in a corner: doing nothing leaves the human no move of its
    # own, so every block move that opens an exit scores higher than doing nothing.
    s = corner_start(5, 0)
    emp = Empowerment(5, np.random.default_rng(0), "count", horizon=2, n_sequences=2000)
    scores = emp.scores(block_moves(s, 5))
    assert scores[1:].min() > scores[0]


def test_goal_inference_puts_the_block_on_the_goal_and_then_loops_when_the_goal_is_missing():
    # The paper's failure mode: the human is trapped in the corner, its goal (1, 1) is not in the
    # small goal set, the assistant clears the way toward the wrong goals by pushing the block
    # onto the true goal; the human steps next to it and waits forever.
    start, goal = corner_start(5, 0), (1, 1)
    gi = GoalInference([(0, 3), (0, 4)], 5, beta=2.0, rng=np.random.default_rng(0))
    first = gi.act(human_step(start, goal, 5))
    assert goal in first.blocks
    gi = GoalInference([(0, 3), (0, 4)], 5, beta=2.0, rng=np.random.default_rng(0))
    result = run_trial(start, goal, 5, gi.observe, gi.act, max_steps=200)
    assert result.steps is None
    assert goal in result.final.blocks and result.final.human == (0, 1)
    # Switching to empowerment from the stuck state frees the goal (paper, section 4.1 analysis).
    emp = Empowerment(5, np.random.default_rng(1), "count", n_sequences=200)
    assert run_trial(result.final, goal, 5, emp.observe, emp.act, max_steps=200).steps is not None


def test_goal_inference_recovers_when_the_goal_is_in_the_set():
    # Same start with the true goal in the set: waiting next to the block is evidence for it.
    start, goal = corner_start(5, 0), (1, 1)
    for seed in range(5):
        gi = GoalInference([(0, 4), goal], 5, beta=2.0, rng=np.random.default_rng(seed))
        assert run_trial(start, goal, 5, gi.observe, gi.act, max_steps=50).steps is not None
        assert gi.most_likely() == goal


def test_goal_inference_belief_follows_the_human():
    gi = GoalInference([(0, 0), (0, 4), (4, 2)], 5, beta=2.0, rng=np.random.default_rng(0))
    before = State((2, 2), ())
    gi.observe(before, State((2, 3), ()))  # a step right: toward (0, 4)
    p = gi.belief()
    assert p[1] > p[0] and p[1] > p[2] and p.sum() == pytest.approx(1.0)
    # A goal the human stands on (without the trial ending) is ruled out.
    gi.observe(State((1, 4), ()), State((0, 4), ()))
    assert gi.belief()[1] == 0.0


@pytest.mark.parametrize("size", [3, 5, 6])
def test_oracle_always_succeeds(size):
    starts = [corner_start(size, k) for k in range(4)] + [centre_start(size)]
    for start in starts:
        for goal in itertools.product(range(size), repeat=2):
            if goal == start.human:
                continue
            oracle = Oracle(goal, size)
            result = run_trial(start, goal, size, oracle.observe, oracle.act)
            assert result.steps is not None, (start, goal)
            # Helping never costs the human more than its shortest path plus one wait per block.
            manhattan = abs(goal[0] - start.human[0]) + abs(goal[1] - start.human[1])
            assert result.steps <= manhattan + len(start.blocks) + 1, (start, goal)


def test_oracle_succeeds_from_random_states_too():
    # Including dead ends goal inference can leave behind, e.g. the block in the human's way can
    # only go onto the goal: (0, 0) human, blocks (0, 1), (1, 1), goal (0, 2).
    dead_end = State((0, 0), ((0, 1), (1, 1)))
    oracle = Oracle((0, 2), 5)
    assert run_trial(dead_end, (0, 2), 5, oracle.observe, oracle.act, 20).steps is not None
    rng = np.random.default_rng(0)
    for _ in range(2000):
        n_blocks = int(rng.integers(1, 6))
        human, goal, *blocks = (divmod(int(c), 5) for c in rng.permutation(25)[: n_blocks + 2])
        oracle = Oracle(goal, 5)
        start = State(human, tuple(blocks))
        result = run_trial(start, goal, 5, oracle.observe, oracle.act, 200)
        assert result.steps is not None, (start, goal)


def test_help_toward_never_blocks_the_goal_it_helps_toward():
    start = corner_start(5, 0)
    for goal in itertools.product(range(5), repeat=2):
        assert goal not in help_toward(start, goal, 5).blocks or goal in start.blocks


def test_goal_draws_exclude_the_start_unless_original():
    rng = np.random.default_rng(0)
    s = centre_start(5)
    goals = {draw_goal(s, 5, rng) for _ in range(2000)}
    assert len(goals) == 24 and s.human not in goals
    original = {draw_goal(s, 5, rng, original=True) for _ in range(2000)}
    assert original == set(itertools.product(range(4), repeat=2))


def test_table_command_writes_markdown_and_csv_deterministically(tmp_path):
    cfg = tyro.cli(
        GridworldConfig,
        args=[
            "--trials", "3", "--seed", "7", "--n-sequences", "40", "--max-steps", "60",
            "--out-md", str(tmp_path / "g.md"), "--out-csv", str(tmp_path / "g.csv"),
        ],
    )  # fmt: skip
    cfg.run()
    md = (tmp_path / "g.md").read_text()
    assert "--seed 7" in md and "| 4.35 |" in md and "| 1.91 |" in md
    rows = list(csv.DictReader((tmp_path / "g.csv").open()))
    assert len(rows) == 2 * len(ROWS)
    oracle = [r for r in rows if r["assistant"] == "Oracle"]
    assert all(r["successes"] == "3" for r in oracle)
    assert {r["paper_success_pct"] for r in rows if r["assistant"] == "GI (known)"} == {
        str(v.success_pct)
        for s in paper.GRIDWORLD.values()
        for (assistant, _), v in s.items()
        if assistant == "GI (known)"
    }
    again = GridworldConfig(trials=3, seed=7, n_sequences=40, max_steps=60)
    assert [r.successes for r in again.run_scenario("corner")] == [
        int(r["successes"]) for r in rows if r["scenario"] == "corner"
    ]
