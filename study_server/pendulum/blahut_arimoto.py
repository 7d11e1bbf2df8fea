"""Channel capacity of discrete memoryless channels by the Blahut-Arimoto algorithm.

Empowerment of a state is the capacity of the channel from n-step action sequences to final states
(paper eq. 1); for a tabular channel ``p(y | x)`` Blahut (1972) and Arimoto (1972) find it by
alternating ``q(y) = sum_x p(x) p(y | x)`` and ``p(x) <- p(x) exp D(p(.|x) || q)``. Every step
brackets the capacity: ``log sum_x p(x) exp D_x <= C <= max_x D_x``; we stop when the bracket is
narrower than ``tol`` and return its lower end, so a result never exceeds the true capacity (nor
``log2`` of the number of inputs). Batched: leading axes are independent channels.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Capacity(NamedTuple):
    bits: np.ndarray  # (...,) capacity lower bound in bits
    upper_bits: np.ndarray  # (...,) upper bound in bits
    p_x: np.ndarray  # (..., X) the capacity-achieving input distribution found
    iterations: int


def blahut_arimoto(channel: np.ndarray, tol: float = 1e-4, max_iter: int = 10_000) -> Capacity:
    """Capacity of ``channel[..., x, y] = p(y | x)`` (rows sum to 1), in bits."""
    p_yx = np.asarray(channel, dtype=np.float64)
    if p_yx.ndim < 2:
        raise ValueError("channel must have shape (..., inputs, outputs)")
    if max_iter < 1:
        raise ValueError(f"max_iter must be at least 1, got {max_iter}")
    if not np.allclose(p_yx.sum(-1), 1.0, atol=1e-6) or (p_yx < 0).any():
        raise ValueError("every row of the channel must be a probability distribution")
    batch, n_x = p_yx.shape[:-2], p_yx.shape[-2]
    # sum_y p log p per input, with 0 log 0 = 0.
    neg_entropy = np.where(p_yx > 0, p_yx * np.log(np.where(p_yx > 0, p_yx, 1.0)), 0.0).sum(-1)
    p_x = np.full((*batch, n_x), 1.0 / n_x)
    tol_nats = tol * np.log(2)
    iterations = 0
    while iterations < max_iter:
        iterations += 1
        q = np.matmul(p_x[..., None, :], p_yx)[..., 0, :]  # (..., Y)
        log_q = np.log(np.where(q > 0, q, 1.0))  # q = 0 only where every p(y|x) = 0
        d = neg_entropy - np.matmul(p_yx, log_q[..., :, None])[..., 0]  # D(p(.|x) || q), nats
        d_max = d.max(-1, keepdims=True)
        w = p_x * np.exp(d - d_max)
        lower = np.log(w.sum(-1)) + d_max[..., 0]
        upper = d_max[..., 0]
        p_x = w / w.sum(-1, keepdims=True)
        if np.all(upper - lower < tol_nats):
            break
    return Capacity(lower / np.log(2), upper / np.log(2), p_x, iterations)
