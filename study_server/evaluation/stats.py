"""Statistics of the paper's user study: paired t-test and interval, Bonferroni, Cronbach's alpha,
mode.

Every function takes plain sequences and returns a small frozen result whose fields are either
numbers or ``None`` with a ``note`` saying why the number is undefined (n < 2, zero variance):
with a handful of pilot participants these cases are normal and must not crash the report.

The tests check each against a textbook twin computed from the formula (tests/stat_oracles.py).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats


@dataclass(frozen=True)
class PairedTTest:
    """Paired two-sample t-test of ``a - b`` (the paper's "paired two-sample t-Test")."""

    n: int
    mean_diff: float | None
    sd_diff: float | None
    t: float | None
    df: int | None
    p: float | None
    note: str  # "" when every number is defined, else why not


def _paired(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    x = np.asarray(a, dtype=np.float64)
    y = np.asarray(b, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"paired samples need equal 1-d shapes, got {x.shape} and {y.shape}")
    return x - y


def _undefined(d: np.ndarray) -> PairedTTest | None:
    n = int(d.size)
    if n < 2:
        mean = float(d.mean()) if n else None
        return PairedTTest(n, mean, None, None, None, None, f"n/a: n = {n} pair(s), need >= 2")
    sd = float(d.std(ddof=1))
    # Compare with a tolerance: floating sums of equal differences leave ~1e-16 of "variance".
    if sd <= 1e-12 * max(1.0, float(np.abs(d).max())):
        return PairedTTest(
            n, float(d.mean()), 0.0, None, n - 1, None, "n/a: all paired differences are equal"
        )
    return None


def paired_ttest(a: Sequence[float], b: Sequence[float]) -> PairedTTest:
    """Two-sided paired t-test with ``scipy.stats.ttest_rel``; ``a`` and ``b`` align by index."""
    d = _paired(a, b)
    bad = _undefined(d)
    if bad is not None:
        return bad
    res = stats.ttest_rel(np.asarray(a, float), np.asarray(b, float))
    return PairedTTest(
        n=int(d.size),
        mean_diff=float(d.mean()),
        sd_diff=float(d.std(ddof=1)),
        t=float(res.statistic),
        df=int(d.size - 1),
        p=float(res.pvalue),
        note="",
    )


@dataclass(frozen=True)
class PairedInterval:
    """The mean of the paired differences ``a - b`` with its t confidence interval."""

    n: int
    mean_diff: float | None
    low: float | None
    high: float | None
    level: float
    note: str  # "" when every number is defined, else why not


def paired_interval(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> PairedInterval:
    """mean(d) +/- t_{(1 + level) / 2, n - 1} * sd(d) / sqrt(n), d = a - b (Student's t)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    d = _paired(a, b)
    bad = _undefined(d)
    if bad is not None:
        mean = bad.mean_diff
        if bad.sd_diff == 0.0:  # every difference the same: the interval is that point
            return PairedInterval(bad.n, mean, mean, mean, level, bad.note)
        return PairedInterval(bad.n, mean, None, None, level, bad.note)
    n, mean, sd = int(d.size), float(d.mean()), float(d.std(ddof=1))
    half = float(stats.t.ppf((1.0 + level) / 2.0, n - 1)) * sd / math.sqrt(n)
    return PairedInterval(n, mean, mean - half, mean + half, level, "")


Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def wilson(k: int, n: int) -> tuple[float, float]:
    """Wilson score 95 % interval of a proportion k / n, in %."""
    p = k / n
    centre = (p + Z95**2 / (2 * n)) / (1 + Z95**2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n)) / (1 + Z95**2 / n)
    return 100 * (centre - half), 100 * (centre + half)


def bonferroni(p: float | None, m: int) -> float | None:
    """Bonferroni-corrected p for one of ``m`` comparisons: min(1, m * p)."""
    if m < 1:
        raise ValueError(f"m must be >= 1, got {m}")
    return None if p is None else min(1.0, m * p)


@dataclass(frozen=True)
class Alpha:
    """Cronbach's alpha of k items answered by n respondents."""

    k: int
    n: int
    alpha: float | None
    note: str


def _item_matrix(items: Sequence[Sequence[float]]) -> np.ndarray:
    x = np.asarray(items, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"items must be k x n (items x respondents), got shape {x.shape}")
    return x


def cronbach_alpha(items: Sequence[Sequence[float]]) -> Alpha:
    """alpha = k / (k - 1) * (1 - sum_i var(item_i) / var(sum of items)), sample variances.

    ``items`` is k rows (items) by n columns (respondents), no missing answers.
    """
    x = _item_matrix(items)
    k, n = x.shape
    if k < 2:
        return Alpha(k, n, None, f"n/a: {k} item(s), need >= 2")
    if n < 2:
        return Alpha(k, n, None, f"n/a: n = {n} respondent(s), need >= 2")
    total_var = float(x.sum(axis=0).var(ddof=1))
    if total_var <= 1e-12:
        return Alpha(k, n, None, "n/a: every respondent has the same total score")
    item_var = float(x.var(axis=1, ddof=1).sum())
    return Alpha(k, n, k / (k - 1) * (1.0 - item_var / total_var), "")


@dataclass(frozen=True)
class Summary:
    """Mean +/- sample sd and mode of a set of answers or rates."""

    n: int
    mean: float | None
    sd: float | None  # None when n < 2
    mode: float | None  # the smallest of the most frequent values (scipy.stats.mode's rule)
    mode_ties: tuple[float, ...]  # every value sharing the top count, ascending


def summarize(values: Sequence[float]) -> Summary:
    x = [float(v) for v in values]
    n = len(x)
    if n == 0:
        return Summary(0, None, None, None, ())
    mean = math.fsum(x) / n
    sd = math.sqrt(math.fsum((v - mean) ** 2 for v in x) / (n - 1)) if n >= 2 else None
    counts = Counter(x)
    top = max(counts.values())
    ties = tuple(sorted(v for v, c in counts.items() if c == top))
    return Summary(n, mean, sd, ties[0], ties)


def fmt(value: float | None, digits: int = 3) -> str:
    """Fixed formatting for tables: the same number always prints as the same string."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    out = f"{value:.{digits}f}"
    return "0." + "0" * digits if out == "-0." + "0" * digits else out


def fmt_p(p: float | None) -> str:
    """p-values: 4 decimals, and "<0.0001" below that, as papers print them."""
    if p is None:
        return "n/a"
    return "<0.0001" if p < 1e-4 else f"{p:.4f}"
