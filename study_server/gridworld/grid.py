"""The blocks gridworld of the paper's section 4.1: a greedy human, heavy blocks, one assistant.

Grid
    ``size`` x ``size`` cells (5 x 5 in the paper's code), addressed ``(row, col)`` with row 0 at
    the top. A cell holds at most one thing: the human or one block. The goal is a cell only the
    human knows; it may lie under a block (the original code's ``--block_goal``, the setting of the
    paper's runs), which the human must then wait to be moved.

Moves (in this order wherever order breaks a tie)
    left ``(0, -1)``, down ``(+1, 0)``, right ``(0, +1)``, up ``(-1, 0)``. A move into a wall or an
    occupied cell does not happen.

One time step
    1. The human moves: to the free neighbouring cell closest to its goal (Euclidean distance, as
       in the original code) if that is strictly closer than where it stands, else it waits. It
       cannot push blocks. If it now stands on its goal the trial ends: ``steps`` is the number of
       time steps so far, counting this one (the original code reports one fewer: its loop index).
    2. The assistant moves at most one block to a free neighbouring cell, or does nothing. It sees
       the human and the blocks, never the goal.

Scenarios (paper Table 1)
    ``corner``: the human starts in one of the four corners (drawn per trial), trapped by two
    blocks on its two neighbouring cells. ``centre``: the human starts in the centre cell with four
    blocks on its four neighbours. Each trial draws the goal uniformly from every cell except the
    human's start (the original code drew rows and columns with ``randint(0, size - 1)``, which
    never yields the last row or column, and allowed the start cell).

Failure
    The human has not reached its goal after ``MAX_STEPS`` = 1000 time steps.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterator
from typing import NamedTuple

import numpy as np

Cell = tuple[int, int]

MAX_STEPS = 1000
# (row, col) deltas; index 4 ("stay") is used where a random action may also be a no-op.
MOVES: tuple[Cell, ...] = ((0, -1), (1, 0), (0, 1), (-1, 0))
MOVE_NAMES = ("left", "down", "right", "up")
SCENARIOS = ("corner", "centre")


class State(NamedTuple):
    """Where the human and the blocks are. Blocks are interchangeable; their order is arbitrary."""

    human: Cell
    blocks: tuple[Cell, ...]


def dist2(a: Cell, b: Cell) -> int:
    """Squared Euclidean distance: same order as the distance, exact in integers."""
    return (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2


def neighbours(cell: Cell, size: int) -> Iterator[Cell]:
    """In-grid neighbouring cells in the move order left, down, right, up."""
    for dr, dc in MOVES:
        r, c = cell[0] + dr, cell[1] + dc
        if 0 <= r < size and 0 <= c < size:
            yield (r, c)


def is_free(state: State, cell: Cell, size: int) -> bool:
    """In the grid and holding neither the human nor a block."""
    inside = 0 <= cell[0] < size and 0 <= cell[1] < size
    return inside and cell != state.human and cell not in state.blocks


def greedy_next(human: Cell, goal: Cell, size: int, blocked: Collection[Cell] = ()) -> Cell:
    """The greedy human's next cell: the closest free neighbour if strictly closer, else stay.

    With ``blocked=()`` this is the step the human would take on an empty grid, which is what a
    helping assistant tries to clear.
    """
    best, best_d = human, dist2(human, goal)
    for cell in neighbours(human, size):
        if cell in blocked:
            continue
        d = dist2(cell, goal)
        if d < best_d:
            best, best_d = cell, d
    return best


def human_step(state: State, goal: Cell, size: int) -> State:
    """The state after the greedy human's move (or wait)."""
    return State(greedy_next(state.human, goal, size, state.blocks), state.blocks)


def move_block(state: State, index: int, to: Cell) -> State:
    """The state with block ``index`` at ``to`` (the caller checks that ``to`` is free)."""
    blocks = list(state.blocks)
    blocks[index] = to
    return State(state.human, tuple(blocks))


def block_moves(state: State, size: int) -> list[State]:
    """Every state one assistant action can make: nothing first, then each legal block move."""
    out = [state]
    for i, block in enumerate(state.blocks):
        for cell in neighbours(block, size):
            if is_free(state, cell, size):
                out.append(move_block(state, i, cell))
    return out


def corner_start(size: int, corner: int) -> State:
    """Human in corner 0..3 (top-left, top-right, bottom-left, bottom-right), both exits blocked."""
    last = size - 1
    human = ((0, 0), (0, last), (last, 0), (last, last))[corner]
    return State(human, tuple(neighbours(human, size)))


def centre_start(size: int) -> State:
    """Human in the centre cell, a block on each of its four neighbours."""
    c = size // 2
    return State((c, c), tuple(neighbours((c, c), size)))


def scenario_start(scenario: str, size: int, rng: np.random.Generator) -> State:
    """The start state of a scenario; ``corner`` draws its corner from ``rng``."""
    if scenario == "corner":
        return corner_start(size, int(rng.integers(4)))
    if scenario == "centre":
        if size < 3:
            raise ValueError(f"centre scenario needs size >= 3, got {size}")
        return centre_start(size)
    raise ValueError(f"unknown scenario {scenario!r}; expected one of {SCENARIOS}")


def draw_goal(start: State, size: int, rng: np.random.Generator, original: bool = False) -> Cell:
    """A goal drawn uniformly from every cell except the human's start (blocked cells included).

    ``original`` draws as the paper's code did: row and column uniform in 0..size-2, start allowed.
    """
    if original:
        r, c = rng.integers(size - 1, size=2)
        return (int(r), int(c))
    cells = [(r, c) for r in range(size) for c in range(size) if (r, c) != start.human]
    return cells[int(rng.integers(len(cells)))]


class TrialResult(NamedTuple):
    """``steps`` is None when the human did not reach the goal within ``max_steps``."""

    steps: int | None
    final: State


def run_trial(
    start: State,
    goal: Cell,
    size: int,
    observe: Callable[[State, State], None],
    act: Callable[[State], State],
    max_steps: int = MAX_STEPS,
) -> TrialResult:
    """Alternate human move and assistant action until the human is on its goal or time is up.

    ``observe(before, after)`` is shown each human move; ``act(state)`` returns the state after
    the assistant's action and must only move one block (the assistants in ``assistants`` do).
    """
    state = start
    for step in range(1, max_steps + 1):
        before = state
        state = human_step(state, goal, size)
        if state.human == goal:
            return TrialResult(step, state)
        observe(before, state)
        state = act(state)
    return TrialResult(None, state)
