"""The assistants of the paper's Table 1: goal inference, empowerment (counting and proxy), oracle.

Each assistant has ``observe(before, after)`` (shown every human move) and ``act(state) -> state``
(one block move or nothing). None of them sees the goal except the oracle.

Helping toward a goal (``help_toward``; goal inference and oracle)
    If the greedy human can already move closer to the goal, do nothing. Otherwise clear the cell
    the human would step into on an empty grid (if that block cannot move, the next best cell
    that gets it closer): move its block to the free neighbouring cell farthest from the goal
    (never onto the goal itself; ties in move order). If no such block can move, first move a
    block beside one of them aside the same way. The paper does not say how a block is moved
    aside; the original code took the first free cell in move order.

Goal inference (``GoalInference``)
    A belief over a candidate goal set, uniform at first, updated by Bayes from every human move
    with a Boltzmann-rational likelihood over the moves the assistant thinks the human has (wait,
    or step into any free neighbouring cell): ``P(next | g) ~ exp(-beta * |next - g|)``. A cell
    the human has stood on gets likelihood 0 (the trial would have ended there). The assistant
    helps toward the most likely goal (ties drawn at random). Sets (paper: Large = every cell,
    Small = two goals): known = the true goal is in the set, unknown = it is not. The paper does
    not give its likelihood; its code added or subtracted a fixed amount per move and ignored
    waits, and planned on the expected action over goals rather than the most likely goal.
    ``beta`` defaults to 2 per cell: a wrong goal loses about a factor e^2 each time the human
    passes up a move toward it.

Empowerment by counting (``Empowerment(estimator="count")``)
    For each possible action (nothing, or a legal block move), sample ``n_sequences`` = 1000
    open-loop sequences of ``horizon`` = 10 random assistant actions (a uniform block, and a
    uniform one of the four moves or stay; an illegal move does nothing) followed by one random
    human action (a uniform one of the four moves or stay), and count the distinct final
    (human, set of block cells) states; empowerment = log2 of that count. The assistant takes
    the action whose resulting state has the largest empowerment (ties drawn at random). This
    follows the original code (its human move came from the assistant's action range, so it
    mostly stayed; here it is uniform over the human's own five actions). Blocks are counted as
    a set: swapping two blocks is the same state. The same sampled sequences score every
    candidate action at a decision, so candidates differ by their state, not by sampling luck.

Empowerment proxy (``Empowerment(estimator="variance")``)
    The paper's Algorithm 1 on the same rollouts: the variance of the flattened final-state
    vectors (human row, col, then each block's row, col), one number per candidate. Flattening
    pools coordinates with different means, so this also grows with how far apart the human and
    blocks sit (blocks in opposite corners score high even when they cannot move).
    ``estimator="centred-variance"`` centres each coordinate over the samples first (the mean of
    the per-coordinate variances): a diversity measure free of that term.

Oracle (``Oracle``)
    Knows the goal and helps toward it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from study_server.gridworld.grid import (
    Cell,
    State,
    block_moves,
    dist2,
    greedy_next,
    is_free,
    move_block,
    neighbours,
)

# (row, col) deltas of a random action; the last one is "stay".
ACTION_DELTAS = np.array([(0, -1), (1, 0), (0, 1), (-1, 0), (0, 0)], dtype=np.int64)
ESTIMATORS = ("count", "variance", "centred-variance")


def help_toward(state: State, goal: Cell, size: int) -> State:
    """The state after helping a greedy human toward ``goal`` (see the module docstring)."""
    human = state.human
    if greedy_next(human, goal, size, state.blocks) != human:
        return state
    # The human is stuck, so every neighbouring cell that would get it closer holds a block.
    d_human = dist2(human, goal)
    closer = [c for c in neighbours(human, size) if dist2(c, goal) < d_human]
    closer.sort(key=lambda c: dist2(c, goal))  # stable: ties stay in move order
    for step in closer:
        if (dest := _aside(state, step, goal, size)) is not None:
            return move_block(state, state.blocks.index(step), dest)
    # Nowhere to put them but the goal: first move a block beside one of them out of the way.
    for step in closer:
        for cell in neighbours(step, size):
            if cell in state.blocks and (dest := _aside(state, cell, goal, size, avoid=step)):
                return move_block(state, state.blocks.index(cell), dest)
    return state


def _aside(state: State, block: Cell, goal: Cell, size: int, avoid: Cell | None = None):
    """The free neighbouring cell of ``block`` farthest from ``goal`` (never the goal), or None."""
    dests = [
        c for c in neighbours(block, size) if is_free(state, c, size) and c not in (goal, avoid)
    ]
    return max(dests, key=lambda c: dist2(c, goal)) if dests else None  # first farthest wins


class Oracle:
    """Knows the goal; helps the greedy human toward it."""

    def __init__(self, goal: Cell, size: int):
        self.goal, self.size = goal, size

    def observe(self, before: State, after: State) -> None:
        pass

    def act(self, state: State) -> State:
        return help_toward(state, self.goal, self.size)


class GoalInference:
    """Bayesian goal inference over ``goals`` with a Boltzmann-rational human model."""

    def __init__(self, goals: Sequence[Cell], size: int, beta: float, rng: np.random.Generator):
        if not goals:
            raise ValueError("goal inference needs at least one candidate goal")
        self.goals = np.array(goals, dtype=np.int64).reshape(-1, 2)
        self.size, self.beta, self.rng = size, beta, rng
        self.log_belief = np.zeros(len(self.goals))

    def belief(self) -> np.ndarray:
        p = np.exp(self.log_belief - self.log_belief.max())
        return p / p.sum()

    def observe(self, before: State, after: State) -> None:
        options = [before.human] + [
            c for c in neighbours(before.human, self.size) if is_free(before, c, self.size)
        ]
        opts = np.array(options, dtype=np.int64)
        d = np.sqrt(((opts[:, None, :] - self.goals[None, :, :]) ** 2).sum(-1))  # (options, goals)
        logits = -self.beta * d
        log_norm = np.logaddexp.reduce(logits, axis=0)
        log_lik = logits[options.index(after.human)] - log_norm
        # Wherever the human has stood is not its goal: the trial would have ended there.
        log_lik[(self.goals == after.human).all(axis=1)] = -np.inf
        log_lik[(self.goals == before.human).all(axis=1)] = -np.inf
        log_belief = self.log_belief + log_lik
        if np.isneginf(log_belief).all():
            # All candidates ruled out: the set is wrong, so start over from those still possible.
            log_belief = np.where((self.goals == after.human).all(axis=1), -np.inf, 0.0)
            if np.isneginf(log_belief).all():
                log_belief = np.zeros(len(self.goals))
        self.log_belief = log_belief - log_belief.max()

    def most_likely(self) -> Cell:
        best = np.flatnonzero(self.log_belief == self.log_belief.max())
        r, c = self.goals[best[int(self.rng.integers(len(best)))]]
        return (int(r), int(c))

    def act(self, state: State) -> State:
        return help_toward(state, self.most_likely(), self.size)


class Sequences:
    """Open-loop random action sequences: ``horizon`` assistant actions, then one human action."""

    def __init__(self, block: np.ndarray, block_action: np.ndarray, human_action: np.ndarray):
        self.block, self.block_action, self.human_action = block, block_action, human_action

    @classmethod
    def sample(cls, rng: np.random.Generator, n: int, horizon: int, n_blocks: int) -> Sequences:
        return cls(
            rng.integers(n_blocks, size=(n, horizon)),
            rng.integers(len(ACTION_DELTAS), size=(n, horizon)),
            rng.integers(len(ACTION_DELTAS), size=n),
        )

    @classmethod
    def all(cls, horizon: int, n_blocks: int) -> Sequences:
        """Every sequence once (exact counting on tiny problems)."""
        per_step = n_blocks * len(ACTION_DELTAS)
        grids = np.meshgrid(
            *[np.arange(per_step)] * horizon, np.arange(len(ACTION_DELTAS)), indexing="ij"
        )
        flat = [g.ravel() for g in grids]
        steps = np.stack(flat[:horizon], axis=1) if horizon else np.zeros((len(flat[-1]), 0), int)
        return cls(steps // len(ACTION_DELTAS), steps % len(ACTION_DELTAS), flat[-1])

    def __len__(self) -> int:
        return len(self.human_action)


def step_table(size: int) -> np.ndarray:
    """``table[cell, action]``: the cell an action leads to on an empty grid, -1 off the grid.

    Cells are numbered ``row * size + col``; actions index ``ACTION_DELTAS`` (4 = stay).
    """
    rc = np.stack(np.divmod(np.arange(size * size), size), axis=1)  # (cells, 2)
    target = rc[:, None, :] + ACTION_DELTAS[None, :, :]
    inside = ((target >= 0) & (target < size)).all(axis=2)
    return np.where(inside, target[..., 0] * size + target[..., 1], -1)


def final_states(states: Sequence[State], seqs: Sequences, size: int) -> np.ndarray:
    """Final positions after each sequence from each state: (states, sequences, 1 + blocks, 2).

    Entity 0 is the human, entities 1.. the blocks, in each state's block order.
    """
    start = np.array([[s.human, *s.blocks] for s in states], dtype=np.int64)  # (C, E, 2)
    n_c, n_e = start.shape[:2]
    n_s = len(seqs)
    # Cell numbers in one flat array: entity e of rollout m sits at flat[m * n_e + e].
    pos = np.repeat(start[:, None, :, 0] * size + start[:, None, :, 1], n_s, axis=1)
    pos = pos.reshape(n_c * n_s, n_e)
    flat = pos.reshape(-1)
    table = step_table(size)
    base = np.arange(n_c * n_s) * n_e
    moves = [
        (np.tile(seqs.block[:, t] + 1, n_c), np.tile(seqs.block_action[:, t], n_c))
        for t in range(seqs.block.shape[1])
    ]
    moves.append((np.zeros(n_c * n_s, dtype=np.int64), np.tile(seqs.human_action, n_c)))
    for who, action in moves:
        idx = base + who
        cur = flat[idx]
        target = table[cur, action]
        # Staying (target == cur) is legal; any other move needs an in-grid, unoccupied cell.
        taken = (pos == target[:, None]).any(axis=1) & (target != cur)
        flat[idx] = np.where((target >= 0) & ~taken, target, cur)
    row, col = np.divmod(pos, size)
    return np.stack([row, col], axis=-1).reshape(n_c, n_s, n_e, 2)


def count_empowerment(final: np.ndarray, size: int) -> np.ndarray:
    """log2 of the number of distinct final states per start state, for ``final_states`` output.

    States are (human cell, set of block cells): blocks are sorted before comparing.
    """
    cells = final[..., 0] * size + final[..., 1]  # (C, S, E)
    cells = np.concatenate([cells[..., :1], np.sort(cells[..., 1:], axis=-1)], axis=-1)
    base = size * size
    if base ** cells.shape[-1] < 2**62:
        codes = (cells * base ** np.arange(cells.shape[-1])).sum(-1)
        codes = np.sort(codes, axis=1)
        counts = 1 + (np.diff(codes, axis=1) != 0).sum(axis=1)
    else:
        counts = np.array([len(np.unique(c, axis=0)) for c in cells])
    return np.log2(counts)


def variance_proxy(final: np.ndarray, centred: bool = False) -> np.ndarray:
    """The paper's Algorithm 1: variance of the flattened final-state vectors, per start state.

    ``centred`` subtracts each coordinate's mean over the samples before flattening; blocks are
    put in (row, col) order first so that, as for counting, which block is where does not matter.
    """
    key = final[:, :, 1:, 0] * (final.max() + 1) + final[:, :, 1:, 1]
    order = np.argsort(key, axis=-1, kind="stable")[..., None]
    blocks = np.take_along_axis(final[:, :, 1:], order, axis=2)
    f = np.concatenate([final[:, :, :1], blocks], axis=2)
    f = f.reshape(final.shape[0], final.shape[1], -1).astype(np.float64)
    if centred:
        f = f - f.mean(axis=1, keepdims=True)
    return f.reshape(len(f), -1).var(axis=1)


class Empowerment:
    """Takes the block move that leaves the state of highest (estimated) empowerment."""

    def __init__(
        self,
        size: int,
        rng: np.random.Generator,
        estimator: str = "count",
        horizon: int = 10,
        n_sequences: int = 1000,
    ):
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
        self.size, self.rng, self.estimator = size, rng, estimator
        self.horizon, self.n_sequences = horizon, n_sequences

    def observe(self, before: State, after: State) -> None:
        pass

    def scores(self, candidates: Sequence[State]) -> np.ndarray:
        seqs = Sequences.sample(self.rng, self.n_sequences, self.horizon, len(candidates[0].blocks))
        final = final_states(candidates, seqs, self.size)
        if self.estimator == "count":
            return count_empowerment(final, self.size)
        return variance_proxy(final, centred=self.estimator == "centred-variance")

    def act(self, state: State) -> State:
        candidates = block_moves(state, self.size)
        scores = self.scores(candidates)
        best = np.flatnonzero(scores == scores.max())
        return candidates[best[int(self.rng.integers(len(best)))]]
