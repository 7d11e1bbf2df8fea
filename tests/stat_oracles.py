"""Textbook twins of the study statistics (``study_server.evaluation.stats``), for the tests only.

Each computes the same number as its scipy-based counterpart from the formula in any statistics
text, sharing no distribution code with it, so a test can check one against the other.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import special

from study_server.evaluation.stats import (
    Alpha,
    PairedInterval,
    PairedTTest,
    _item_matrix,
    _paired,
    _undefined,
    cronbach_alpha,
)


def paired_ttest_textbook(a: Sequence[float], b: Sequence[float]) -> PairedTTest:
    """The same test from the formula: t = mean(d) / (sd(d) / sqrt(n)), df = n - 1.

    The two-sided p is P(|T| >= |t|) = I_{df / (df + t^2)}(df / 2, 1 / 2), the regularised
    incomplete beta function (the Student t tail identity), so no t-distribution code is shared
    with ``paired_ttest``.
    """
    d = _paired(a, b)
    bad = _undefined(d)
    if bad is not None:
        return bad
    n = d.size
    mean = math.fsum(d) / n
    sd = math.sqrt(math.fsum((v - mean) ** 2 for v in d) / (n - 1))
    t = mean / (sd / math.sqrt(n))
    df = n - 1
    p = float(special.betainc(df / 2.0, 0.5, df / (df + t * t)))
    return PairedTTest(int(n), mean, sd, t, int(df), p, "")


def paired_interval_textbook(
    a: Sequence[float], b: Sequence[float], level: float = 0.95
) -> PairedInterval:
    """The same interval from the formula, its t quantile found by bisection on the two-sided
    tail P(|T| >= t) = I_{df / (df + t^2)}(df / 2, 1 / 2) (no t-distribution code shared)."""
    d = _paired(a, b)
    n = d.size
    mean = math.fsum(d) / n
    sd = math.sqrt(math.fsum((v - mean) ** 2 for v in d) / (n - 1))
    df = n - 1
    lo, hi = 0.0, 1e3
    for _ in range(200):
        mid = (lo + hi) / 2.0
        tail = float(special.betainc(df / 2.0, 0.5, df / (df + mid * mid)))
        lo, hi = (mid, hi) if tail > 1.0 - level else (lo, mid)
    half = (lo + hi) / 2.0 * sd / math.sqrt(n)
    return PairedInterval(int(n), mean, mean - half, mean + half, level, "")


def cronbach_alpha_textbook(items: Sequence[Sequence[float]]) -> Alpha:
    """The covariance form: alpha = k * mean_cov / (mean_var + (k - 1) * mean_cov).

    ``mean_var`` is the mean item variance and ``mean_cov`` the mean of the k(k-1) off-diagonal
    inter-item covariances; algebraically equal to ``cronbach_alpha``.
    """
    x = _item_matrix(items)
    k, n = x.shape
    if k < 2 or n < 2:
        return cronbach_alpha(items)
    cov = np.cov(x, ddof=1)
    mean_var = float(np.trace(cov)) / k
    mean_cov = (float(cov.sum()) - float(np.trace(cov))) / (k * (k - 1))
    denom = mean_var + (k - 1) * mean_cov
    if abs(denom) <= 1e-12:
        return Alpha(k, n, None, "n/a: every respondent has the same total score")
    return Alpha(k, n, k * mean_cov / denom, "")
