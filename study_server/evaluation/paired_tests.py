"""How strong a paired contrast over a handful of seeds is: a family's Holm-adjusted p-values,
the exact sign-flip p-value, and the smallest effect a paired t-test detects with given power.

With 4 to 6 seeds these matter as much as the interval: an unadjusted p of 0.01 is one of a
dozen contrasts on a page, a sign-flip test over 4 seeds cannot give less than 2 / 2^4 = 0.125
whatever the data, and an interval of +-20 points says "not resolved", not "no effect".
The tests check each against an independent computation (scipy's permutation test, a Monte
Carlo power estimate, Holm's procedure written out).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
from scipy import optimize, stats


def holm(pvalues: Sequence[float | None]) -> list[float | None]:
    """Holm's step-down adjustment of a family's p-values (None: not in the family), in order.

    Sorted ascending, the k-th smallest of m becomes max over j <= k of (m - j + 1) p_(j),
    capped at 1; it controls the family-wise error rate with no assumption on dependence.
    """
    present = [(p, i) for i, p in enumerate(pvalues) if p is not None]
    m = len(present)
    out: list[float | None] = [None] * len(pvalues)
    running = 0.0
    for rank, (p, i) in enumerate(sorted(present)):
        running = max(running, min(1.0, (m - rank) * p))
        out[i] = running
    return out


def sign_flip_p(differences: Sequence[float]) -> float | None:
    """The exact two-sided sign-flip (paired permutation) p-value of the mean difference: the
    share of the 2^n sign patterns whose |mean| is at least the observed one. Its floor is
    2 / 2^n (0.125 at 4 seeds, 0.031 at 6). None for fewer than 2 differences."""
    d = np.asarray(differences, dtype=np.float64)
    n = d.size
    if n < 2:
        return None
    observed = abs(d.mean())
    tol = 1e-9 * max(1.0, float(np.abs(d).max()))
    signs = np.array(list(itertools.product((1.0, -1.0), repeat=n)))
    means = np.abs(signs @ d) / n
    return float(np.mean(means >= observed - tol))


def sign_flip_floor(n: int) -> float:
    """The smallest p-value ``sign_flip_p`` can give with ``n`` differences."""
    return 2.0 / 2.0**n


def detectable_effect(n: int, sd: float | None, power: float = 0.8, alpha: float = 0.05):
    """The true mean difference a two-sided paired t-test at ``alpha`` detects with ``power``,
    with ``n`` pairs whose differences have standard deviation ``sd`` (exact: the noncentral t,
    noncentrality delta sqrt(n) / sd). None when it is undefined (n < 2, sd 0 or unknown)."""
    if n < 2 or sd is None or not sd > 0:
        return None
    df = n - 1
    crit = stats.t.ppf(1 - alpha / 2, df)

    def power_at(delta: float) -> float:
        nc = delta * math.sqrt(n) / sd
        return float(stats.nct.sf(crit, df, nc) + stats.nct.cdf(-crit, df, nc))

    high = sd
    while power_at(high) < power:
        high *= 2
    return float(optimize.brentq(lambda x: power_at(x) - power, 0.0, high, xtol=1e-10))
