"""Exact binomial confidence intervals without scipy (core/metrics.py): the regularised
incomplete beta function, the beta quantile and the Clopper-Pearson interval, against scipy
and against closed forms."""
import itertools
import math

import pytest
from scipy.special import betainc
from scipy.stats import beta

from modelo_omnidireccional.core.metrics import (beta_ppf, clopper_pearson,
                                                 regularized_incomplete_beta)


def test_regularized_incomplete_beta_matches_scipy():
    for a, b, x in itertools.product((0.5, 1.0, 2.0, 5.0, 50.0, 200.0),
                                     (0.5, 1.0, 3.0, 10.0, 200.0),
                                     (1e-6, 0.01, 0.3, 0.5, 0.97, 1 - 1e-6)):
        assert regularized_incomplete_beta(a, b, x) == pytest.approx(betainc(a, b, x),
                                                                     rel=1e-10, abs=1e-13)
    assert regularized_incomplete_beta(2.0, 3.0, 0.0) == 0.0
    assert regularized_incomplete_beta(2.0, 3.0, 1.0) == 1.0
    with pytest.raises(ValueError):
        regularized_incomplete_beta(0.0, 1.0, 0.5)


def test_beta_quantile_closed_forms_and_scipy():
    # Beta(1, 1) is uniform; Beta(a, 1) has CDF x^a, so ppf(p) = p^(1/a).
    assert beta_ppf(0.3, 1.0, 1.0) == pytest.approx(0.3, abs=1e-12)
    assert beta_ppf(0.025, 200.0, 1.0) == pytest.approx(0.025 ** (1 / 200), abs=1e-12)
    for p, a, b in ((0.025, 199, 2), (0.975, 3, 198), (0.5, 10, 10), (0.001, 0.5, 4)):
        assert beta_ppf(p, a, b) == pytest.approx(beta.ppf(p, a, b), rel=1e-9, abs=1e-12)


@pytest.mark.parametrize('k, n', [(200, 200), (199, 200), (198, 200), (0, 200), (1, 10),
                                  (5, 10), (57, 60)])
def test_clopper_pearson_matches_scipy(k, n):
    low, high = clopper_pearson(k, n)
    expected_low = 0.0 if k == 0 else beta.ppf(0.025, k, n - k + 1)
    expected_high = 1.0 if k == n else beta.ppf(0.975, k + 1, n - k)
    assert low == pytest.approx(expected_low, rel=1e-9, abs=1e-12)
    assert high == pytest.approx(expected_high, rel=1e-9, abs=1e-12)


def test_clopper_pearson_edges_and_the_relocalization_goal():
    # All n successes: the lower bound is (alpha / 2)^(1 / n) in closed form.
    assert clopper_pearson(200, 200)[0] == pytest.approx(0.025 ** (1 / 200), abs=1e-12)
    # The relocalization goal (ci95_low >= 0.97 over 200 trials) allows one failure, not two.
    assert clopper_pearson(199, 200)[0] >= 0.97 > clopper_pearson(198, 200)[0]
    for bad in ((-1, 10), (11, 10), (1, 0), (1.5, 10)):
        with pytest.raises(ValueError):
            clopper_pearson(*bad)
    assert not math.isnan(clopper_pearson(3, 7, 0.99)[0])
