"""NumPy frequency responses and loop algebra of batched transfer functions.

The toolbox the verifier (:mod:`qftjax.verify`), the per-plant verdicts, the tuner's constraints,
the prefilter stage and the design plots share: every function takes a
:class:`~qftjax.linear.tf.TransferFunction` or a :class:`~qftjax.linear.margins.NpTF` (any object
with ``num``, ``den``, ``delay`` and ``dt``) and works in NumPy, so no JAX operation is dispatched.
"""
from __future__ import annotations

import numpy as np

from qftjax.errors import QFTInputError
from qftjax.linear.kernels import polyadd, polymul
from qftjax.linear.margins import NpTF, as_np, eval_on_grid, grid_points


def freqresp_np(sys, w, dt: float | None = None) -> np.ndarray:
    """Frequency response (batch + (F,)) of a (batched) TF at ``w`` rad/s, NumPy."""
    t = as_np(sys)
    dt = t.dt if dt is None else dt
    return eval_on_grid(NpTF(t.num, t.den, t.delay, dt), grid_points(w, dt))


def series(a: NpTF, b: NpTF) -> NpTF:
    """a·b (delays added; the sample time is ``a``'s)."""
    return NpTF(polymul(a.num, b.num, np), polymul(a.den, b.den, np), np.asarray(a.delay) + np.asarray(b.delay), a.dt)


def unity_feedback(a: NpTF) -> NpTF:
    """a/(1+a) (rational, no delay)."""
    return NpTF(a.num, polyadd(a.den, a.num, np), np.zeros(np.shape(a.delay)), a.dt)


def rational_loop(G, P) -> NpTF:
    """L = G·P as a batched rational TF; delays kept in ``delay`` (continuous) or turned into
    poles at the origin (discrete, integer samples)."""
    L = series(as_np(G), as_np(P))
    if L.dt is not None:
        d = np.round(np.asarray(L.delay) / L.dt).astype(int)
        if np.any(d > 0):
            dmax = int(d.max())
            if np.any(d != dmax):
                raise QFTInputError("plant.delay", "varies across plants", "discrete check needs one delay in samples")
            zpow = np.zeros(dmax + 1)
            zpow[0] = 1.0
            L = NpTF(L.num, polymul(L.den, zpow, np), np.zeros(np.shape(L.delay)), L.dt)
    return L


__all__ = ["freqresp_np", "rational_loop", "series", "unity_feedback"]
