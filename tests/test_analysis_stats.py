"""The study statistics against scipy and against the textbook formulas (to 1e-9)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats
from stat_oracles import cronbach_alpha_textbook, paired_interval_textbook, paired_ttest_textbook

from study_server.evaluation.stats import (
    bonferroni,
    cronbach_alpha,
    fmt,
    fmt_p,
    paired_interval,
    paired_ttest,
    summarize,
)

TOL = 1e-9


def _pairs(seed: int, n: int, effect: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.05, 0.4, size=n)
    return base + effect + rng.normal(0, 0.08, size=n), base


@pytest.mark.parametrize("seed,n,effect", [(0, 20, 0.16), (1, 5, 0.0), (2, 3, -0.1), (3, 40, 0.02)])
def test_paired_ttest_agrees_with_scipy_and_formula(seed, n, effect):
    a, b = _pairs(seed, n, effect)
    ours, book = paired_ttest(a, b), paired_ttest_textbook(a, b)
    ref = stats.ttest_rel(a, b)
    assert ours.note == book.note == ""
    assert ours.df == book.df == n - 1
    assert abs(ours.t - ref.statistic) < TOL and abs(book.t - ref.statistic) < TOL
    assert abs(ours.p - ref.pvalue) < TOL and abs(book.p - ref.pvalue) < TOL
    d = a - b
    assert abs(book.mean_diff - d.mean()) < TOL
    assert abs(book.sd_diff - d.std(ddof=1)) < TOL


@pytest.mark.parametrize("seed,n,level", [(0, 6, 0.95), (1, 4, 0.95), (2, 20, 0.9)])
def test_paired_interval_agrees_with_the_formula(seed, n, level):
    a, b = _pairs(seed, n, 0.1)
    ours, book = paired_interval(a, b, level), paired_interval_textbook(a, b, level)
    assert ours.note == "" and ours.n == n
    for x, y in ((ours.mean_diff, book.mean_diff), (ours.low, book.low), (ours.high, book.high)):
        assert abs(x - y) < TOL
    # The interval excludes 0 exactly when the paired t-test's p is below 1 - level.
    assert (ours.low > 0 or ours.high < 0) == (paired_ttest(a, b).p < 1 - level)


def test_paired_interval_hand_computed_and_undefined():
    # d = (1, 2, 3): mean 2, sd 1, half-width t_{0.975, 2} / sqrt 3 = 4.302653 / 1.732051.
    iv = paired_interval([2, 4, 6], [1, 2, 3])
    assert abs(iv.low - (2 - 2.4841377)) < 1e-6 and abs(iv.high - (2 + 2.4841377)) < 1e-6
    same = paired_interval([2, 3], [1, 2])
    assert (same.low, same.high, same.note) == (1.0, 1.0, "n/a: all paired differences are equal")
    one = paired_interval([2], [1])
    assert one.low is None and one.note.startswith("n/a: n = 1")
    with pytest.raises(ValueError, match="level"):
        paired_interval([1, 2], [0, 0], level=95)


def test_paired_ttest_hand_computed():
    # d = (1, 2, 3): mean 2, sd 1, t = 2 / (1 / sqrt 3) = 2 sqrt 3, df 2.
    res = paired_ttest_textbook([2, 4, 6], [1, 2, 3])
    assert abs(res.t - 2 * math.sqrt(3)) < TOL
    # Student t with 2 df has the closed form P(|T| > t) = 1 - t / sqrt(t^2 + 2).
    assert abs(res.p - (1 - res.t / math.sqrt(res.t**2 + 2))) < TOL


def test_paired_ttest_known_effect_is_significant():
    a, b = _pairs(7, 20, 0.16)  # the paper's Table 3 effect size: 17% -> 33%
    assert paired_ttest(a, b).p < 1e-4


@pytest.mark.parametrize(
    "a,b,why",
    [
        ([0.3], [0.1], "n = 1"),
        ([], [], "n = 0"),
        ([0.5, 0.6, 0.7], [0.4, 0.5, 0.6], "all paired differences are equal"),
        ([0.2, 0.2], [0.2, 0.2], "all paired differences are equal"),
    ],
)
def test_paired_ttest_undefined_cases_say_why(a, b, why):
    for fn in (paired_ttest, paired_ttest_textbook):
        res = fn(a, b)
        assert res.p is None and res.t is None
        assert res.note.startswith("n/a") and why in res.note


def test_paired_ttest_rejects_unpaired():
    with pytest.raises(ValueError):
        paired_ttest([1, 2, 3], [1, 2])


def test_bonferroni():
    assert abs(bonferroni(0.001, 7) - 0.007) < TOL  # Table 4, "made parts of the task easier"
    assert bonferroni(0.2, 7) == 1.0
    assert bonferroni(None, 7) is None
    with pytest.raises(ValueError):
        bonferroni(0.1, 0)


@pytest.mark.parametrize("seed,k,n", [(0, 2, 20), (1, 3, 12), (2, 7, 30), (3, 2, 3)])
def test_cronbach_alpha_two_formulas_agree(seed, k, n):
    rng = np.random.default_rng(seed)
    trait = rng.integers(1, 8, size=n)
    x = np.clip(trait + rng.integers(-1, 2, size=(k, n)), 1, 7).astype(float)
    a1, a2 = cronbach_alpha(x), cronbach_alpha_textbook(x)
    assert a1.note == a2.note == ""
    assert abs(a1.alpha - a2.alpha) < TOL
    # Third route, from scipy/numpy pieces: k/(k-1) * (1 - sum var_i / var(total)).
    item_var = sum(stats.tvar(row) for row in x)
    ref = k / (k - 1) * (1 - item_var / stats.tvar(x.sum(axis=0)))
    assert abs(a1.alpha - ref) < TOL


def test_cronbach_alpha_hand_computed():
    # Items (1,2,3) and (2,3,5): var 1 and 7/3, totals (3,5,8) var 19/3 -> 2 * (1 - 10/19) = 18/19.
    assert abs(cronbach_alpha([[1, 2, 3], [2, 3, 5]]).alpha - 18 / 19) < TOL
    # Identical items are perfectly consistent.
    assert abs(cronbach_alpha([[1, 4, 7, 2], [1, 4, 7, 2]]).alpha - 1.0) < TOL


def test_cronbach_alpha_undefined_cases():
    assert "respondent" in cronbach_alpha([[7], [7]]).note
    assert "item" in cronbach_alpha([[1, 2, 3]]).note
    assert "same total" in cronbach_alpha([[7, 7, 7], [7, 7, 7]]).note
    assert "same total" in cronbach_alpha_textbook([[7, 7, 7], [7, 7, 7]]).note


def test_summarize_mode_matches_scipy():
    vals = [7, 5, 7, 2, 5, 7, 1]
    s = summarize(vals)
    assert s.mode == float(stats.mode(vals).mode) == 7.0
    assert abs(s.mean - np.mean(vals)) < TOL and abs(s.sd - np.std(vals, ddof=1)) < TOL
    tie = summarize([3, 5, 3, 5, 1])
    assert tie.mode == float(stats.mode([3, 5, 3, 5, 1]).mode) == 3.0
    assert tie.mode_ties == (3.0, 5.0)
    assert summarize([4]).sd is None and summarize([]).mean is None


def test_formatting_is_fixed():
    assert fmt(0.1 + 0.2) == "0.300"
    assert fmt(-1e-9) == "0.000"
    assert fmt(None) == "n/a" and fmt(float("nan")) == "n/a"
    assert fmt_p(3e-5) == "<0.0001" and fmt_p(0.0123456) == "0.0123" and fmt_p(None) == "n/a"
