"""Certificate statistics vs scipy's binomial and beta distributions."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from qftjax.errors import QFTInputError
from qftjax.stats import certificate_statement, clopper_pearson_upper, zero_failure_sample_size


def test_paper_sample_size():
    assert zero_failure_sample_size(0.01, 1e-6) == 1375


@given(st.floats(1e-4, 0.5), st.floats(1e-9, 0.5))
@settings(max_examples=200, deadline=None)
def test_sample_size_is_the_smallest(eps, beta):
    n = zero_failure_sample_size(eps, beta)
    assert (1 - eps) ** n <= beta
    assert n == 1 or (1 - eps) ** (n - 1) > beta


@given(st.integers(1, 5000), st.data(), st.floats(1e-8, 0.3))
@settings(max_examples=200, deadline=None)
def test_clopper_pearson_vs_scipy(n, data, beta):
    k = data.draw(st.integers(0, n))
    ub = clopper_pearson_upper(k, n, beta)
    ref = 1.0 if k == n else stats.beta.ppf(1 - beta, k + 1, n - k)
    assert ub == pytest.approx(ref, rel=1e-9, abs=1e-15)
    if k < n:  # defining property: P(Bin(n, ub) <= k) = beta
        assert stats.binom.cdf(k, n, ub) == pytest.approx(beta, rel=1e-6)


def test_zero_failures_meet_epsilon_exactly_at_n():
    n = zero_failure_sample_size(0.01, 1e-6)
    assert clopper_pearson_upper(0, n, 1e-6) <= 0.01 < clopper_pearson_upper(0, n - 1, 1e-6)
    c = certificate_statement(0, n, 0.01, 1e-6)
    assert c["certified"] and c["required_zero_failure_n"] == n
    assert not certificate_statement(1, n, 0.01, 1e-6)["certified"]


@pytest.mark.parametrize("args", [(0.0, 0.1), (1.0, 0.1), (0.1, 0.0), (math.nan, 0.1), ("0.1", 0.1)])
def test_bad_probabilities(args):
    with pytest.raises(QFTInputError):
        zero_failure_sample_size(*args)


def test_bad_counts():
    for k, n in ((-1, 10), (11, 10), (0, 0), (1.5, 10)):
        with pytest.raises(QFTInputError):
            clopper_pearson_upper(k, n, 0.01)
