"""study_server/evaluation/paired_tests.py against independent computations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from study_server.evaluation.paired_tests import (
    detectable_effect,
    holm,
    sign_flip_floor,
    sign_flip_p,
)


def test_holm_is_the_step_down_procedure():
    # Written out: sorted 0.01, 0.02, 0.03, 0.5 of m = 4 -> 0.04, 0.06, 0.06 (monotone), 0.5.
    assert holm([0.03, None, 0.01, 0.5, 0.02]) == pytest.approx([0.06, None, 0.04, 0.5, 0.06])
    assert holm([0.4, 0.6]) == [0.8, 0.8]  # capped and monotone
    assert holm([]) == [] and holm([None]) == [None]


def test_sign_flip_p_is_scipys_exact_paired_permutation_test():
    rng = np.random.default_rng(1)
    for n in (2, 4, 6):
        for _ in range(5):
            d = rng.normal(3, 8, size=n).round(1)
            ref = stats.permutation_test(
                (d,), np.mean, permutation_type="samples", n_resamples=np.inf,
                alternative="two-sided",
            )  # fmt: skip
            assert sign_flip_p(d) == pytest.approx(ref.pvalue)
    # All four differences one sign: the floor, 2 / 16, however large they are.
    assert sign_flip_p([10, 20, 30, 40]) == sign_flip_floor(4) == 0.125
    assert sign_flip_floor(6) == pytest.approx(0.03125) and sign_flip_p([1.0]) is None


def test_the_detectable_effect_has_the_power_it_says():
    n, sd = 6, 15.0
    mde = detectable_effect(n, sd)
    # Monte Carlo: paired t-tests of n differences drawn around the detectable effect.
    rng = np.random.default_rng(0)
    d = rng.normal(mde, sd, size=(40_000, n))
    p = stats.ttest_1samp(d, 0.0, axis=1).pvalue
    assert np.mean(p < 0.05) == pytest.approx(0.8, abs=0.01)
    # A rough normal approximation is below it (the t's heavier tails need more).
    assert (1.96 + 0.84) * sd / np.sqrt(n) < mde
    assert detectable_effect(4, sd) > mde and detectable_effect(6, 0.0) is None
    assert detectable_effect(1, 3.0) is None
