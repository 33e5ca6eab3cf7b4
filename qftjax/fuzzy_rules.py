"""The fuzzy controllers' tables, without JAX: the five labels NB NS ZR PS PB, the
defuzzification methods, the [RECON] rule table and the checks of breakpoints and rule tables
(what a config's ``[fuzzy]`` section is validated with). :mod:`qftjax.fuzzy` (the JAX inference)
re-exports them."""
from __future__ import annotations

import math

import numpy as np

from qftjax.errors import require

LABELS = ("NB", "NS", "ZR", "PS", "PB")
N_LABELS = 5
DEFUZZ_METHODS = ("centroid", "centre_of_sums", "bisector")


def recon_rules():
    """[RECON] rule table: output = round((e + ė)/2), halves away from zero (labels −2..2 = NB..PB).

    Rows are the error label, columns the rate label. Reproduces the paper's rule ZR × PB → PS.
    """
    def r(s):
        return int(math.copysign(math.floor(abs(s) / 2.0 + 0.5), s))
    return tuple(tuple(r(i + j) for j in range(-2, 3)) for i in range(-2, 3))


def validate_breakpoints(a, name):
    a = np.asarray(a)
    require(a.shape == (N_LABELS,) and np.issubdtype(a.dtype, np.number), name,
            a.tolist(), "5 numbers (NB NS ZR PS PB peaks)")
    require(bool(np.all(np.isfinite(a)) and np.all(np.diff(a) > 0)), name, a.tolist(),
            "5 finite, strictly increasing numbers")


def validate_rules(rules, name):
    ok = isinstance(rules, (list, tuple)) and len(rules) == N_LABELS and all(
        isinstance(r, (list, tuple)) and len(r) == N_LABELS and all(
            isinstance(v, (int, np.integer)) and not isinstance(v, bool) and -2 <= v <= 2 for v in r)
        for r in rules)
    require(ok, name, rules, "a 5x5 table of integers -2..2 (NB..PB), rows error, columns rate")
    return tuple(tuple(int(v) for v in r) for r in rules)


__all__ = ["DEFUZZ_METHODS", "LABELS", "N_LABELS", "recon_rules", "validate_breakpoints", "validate_rules"]
