"""The closed-loop functions of a unity-feedback loop L = G·P, defined once (NumPy or JAX).

    |T| = |L/(1+L)| (robust stability, tracking: |F·T|),  |S| = |1/(1+L)| (output disturbance),
    |P·S| (input disturbance),  |G·S| (control effort).

Each is the magnitude of ``numerator / (1 + L)`` with the numerator chosen by the spec kind
(:func:`numerator`). :func:`magnitude_db` works on squared magnitudes (re² + im²), so it is
differentiable everywhere (also where |L| = 0).
"""
from __future__ import annotations

import numpy as np

from qftjax.linear.kernels import array_namespace

KINDS = ("stability", "tracking", "output_disturbance", "input_disturbance", "control_effort")


def numerator(kind: str, L, P=None, G=None, F=None):
    """Closed-loop numerator over 1 + L of a spec kind: L (stability; tracking: F·L), 1, P, G."""
    if kind == "stability":
        return L
    if kind == "tracking":
        return L if F is None else F * L
    if kind == "output_disturbance":
        return None
    if kind == "input_disturbance":
        return P
    if kind == "control_effort":
        return G
    raise ValueError(f"unknown closed-loop kind {kind!r}; one of {KINDS}")


def magnitude(kind: str, L, P=None, G=None, F=None, xp=None):
    """|numerator/(1 + L)| (broadcast over plants and frequencies)."""
    xp = xp or array_namespace(L, P, G, F)
    num = numerator(kind, L, P, G, F)
    return xp.abs((1.0 if num is None else num) / (1.0 + L))


def _db2(x2, xp):
    """dB of a magnitude given its square."""
    return (10.0 / np.log(10.0)) * xp.log(x2 + 1e-300)


def abs2(x, xp=None):
    """|x|² as re² + im² (differentiable at 0)."""
    xp = xp or array_namespace(x)
    return xp.real(x) ** 2 + xp.imag(x) ** 2


def magnitude_db(kind: str, L, P=None, G=None, F=None, xp=None, one_plus_l_db=None):
    """20·log10 |numerator/(1 + L)| from squared magnitudes. ``one_plus_l_db`` (20·log10|1+L|)
    may be passed to share it between kinds."""
    xp = xp or array_namespace(L, P, G, F)
    l1 = _db2(abs2(1.0 + L, xp), xp) if one_plus_l_db is None else one_plus_l_db
    num = numerator(kind, L, P, G, F)
    return -l1 if num is None else _db2(abs2(num, xp), xp) - l1


def db(x, xp=None):
    """20·log10|x| from the squared magnitude."""
    xp = xp or array_namespace(x)
    return _db2(abs2(x, xp), xp)
