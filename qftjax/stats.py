"""Statistics of a Monte Carlo robustness certificate (pure functions, NumPy/SciPy).

A design is checked on N i.i.d. samples of the modelled uncertainty. With k failures the
one-sided Clopper–Pearson bound p̄ satisfies P(violation probability ≤ p̄) ≥ 1 − β; with no
failures it reduces to p̄ = 1 − β^(1/N), so N ≥ ln(1/β)/ln(1/(1−ε)) zero-failure samples certify
P(violation) ≤ ε with confidence 1 − β (ε = 1 %, β = 1e-6: N = 1375).
"""
from __future__ import annotations

import math

from qftjax.errors import finite_number, require


def _check_prob(name: str, v: float) -> None:
    ok = finite_number(v)
    require(ok and 0.0 < v < 1.0, name, v, "a probability strictly between 0 and 1")


def zero_failure_sample_size(epsilon: float, beta: float) -> int:
    """Smallest N with (1 − ε)^N ≤ β: zero failures in N samples certify P(violation) ≤ ε at
    confidence 1 − β."""
    _check_prob("epsilon", epsilon)
    _check_prob("beta", beta)
    n = math.ceil(math.log(1.0 / beta) / -math.log1p(-epsilon))
    # guard the ceiling against rounding in the logarithms
    while n > 1 and (1.0 - epsilon) ** (n - 1) <= beta:
        n -= 1
    while (1.0 - epsilon) ** n > beta:
        n += 1
    return n


def clopper_pearson_upper(k: int, n: int, beta: float) -> float:
    """One-sided Clopper–Pearson upper confidence bound (confidence 1 − β) on a failure
    probability after k failures in n samples: the p with P(Binomial(n, p) ≤ k) = β
    (= the 1 − β quantile of Beta(k + 1, n − k)); 1 when k = n."""
    require(isinstance(n, int) and not isinstance(n, bool) and n >= 1, "n_samples", n,
            "an integer >= 1")
    require(isinstance(k, int) and not isinstance(k, bool) and 0 <= k <= n, "n_failures", k,
            f"an integer in 0..{n}")
    _check_prob("beta", beta)
    if k == n:
        return 1.0
    if k == 0:
        return -math.expm1(math.log(beta) / n)
    from scipy.special import betaincinv
    return float(betaincinv(k + 1, n - k, 1.0 - beta))


def certificate_statement(k: int, n: int, epsilon: float, beta: float) -> dict:
    """The certificate's numbers: the upper bound and whether it is at most ε."""
    _check_prob("epsilon", epsilon)
    ub = clopper_pearson_upper(k, n, beta)
    return dict(n_samples=n, n_failures=k, epsilon=epsilon, beta=beta,
                confidence=1.0 - beta, violation_upper_bound=ub, certified=bool(ub <= epsilon),
                required_zero_failure_n=zero_failure_sample_size(epsilon, beta),
                statement=(f"P(violation) <= {ub:.4g} with confidence {1 - beta:.6g} "
                           f"({k} failures in {n} fresh samples)"))
