"""How a continuous controller is flown: derivative filtering and the sampled loop.

One realisation (:func:`qftjax.linear.kernels.derivative_filter`) serves the verifier, the
tuner, the exports and the design plots; the sampled loop is described by
:class:`qftjax.loop.SampledLoop`. Everything here is NumPy on concrete coefficients.
"""
from __future__ import annotations

import numpy as np

from qftjax.errors import QFTInputError
from qftjax.linear import kernels as K
from qftjax.linear.margins import NpTF, as_np
from qftjax.linear.tf import TransferFunction


def split_polynomial_part(G) -> tuple[np.ndarray, TransferFunction]:
    """G = q(s) + G_p(s) with q a polynomial (descending coefficients) and G_p strictly proper."""
    g = as_np(G)
    if g.num.ndim > 1 or g.den.ndim > 1:
        raise QFTInputError("controller", "batched", "realise one controller at a time")
    q, r = K.polydiv(K.trim(g.num, np), K.trim(g.den, np), np)
    return q, TransferFunction(r, K.trim(g.den, np))


def with_derivative_filter(G, cutoff_hz: float | None, filter_mode: str = "derivative",
                           field: str = "loop.derivative_filter_hz"):
    """The controller as flown with a first-order low-pass F(s) = 1/(s/ω_f + 1) at ``cutoff_hz``
    (:func:`qftjax.linear.kernels.derivative_filter`: ``"derivative"``: only the polynomial part
    through F, c_k·s^k -> c_k·s^k·F^k; ``"error"``: C = G·F^m). Proper controllers and
    ``cutoff_hz=None`` pass through. Returns the type given (TransferFunction or NpTF)."""
    g = as_np(G)
    if cutoff_hz is not None and not (cutoff_hz > 0 and np.isfinite(cutoff_hz)):
        raise QFTInputError(field, cutoff_hz, "a cutoff > 0 Hz (or omit it)")
    if g.num.ndim > 1 or g.den.ndim > 1:
        raise QFTInputError("controller", "batched", "realise one controller at a time")
    num, den = K.trim(g.num, np), K.trim(g.den, np)
    if cutoff_hz is not None:
        num, den = K.derivative_filter(num, den, 2 * np.pi * float(cutoff_hz), filter_mode, np)
    if isinstance(G, TransferFunction):
        return TransferFunction(num, den, G.delay, None)
    return NpTF(num, den, g.delay, None)


def sampled_controller(G, loop, F=None):
    """(G_d, F_d) as flown in ``loop`` (a :class:`qftjax.loop.SampledLoop`): the Tustin image
    (prewarped when ``loop.prewarp_rad_s`` is set) of the filtered controller, and of the
    prefilter with the same map (None without one). NpTF, sample time ``loop.dt``."""
    Gf = with_derivative_filter(as_np(G), loop.derivative_filter_hz, loop.filter_mode)
    gn, gd = K.tustin(Gf.num, Gf.den, loop.dt, loop.prewarp_rad_s, "loop.prewarp_rad_s", np)
    Gd = NpTF(gn, gd, np.asarray(Gf.delay, float), loop.dt)
    if F is None:
        return Gd, None
    f = as_np(F)
    fn, fd = K.tustin(f.num, f.den, loop.dt, loop.prewarp_rad_s, "loop.prewarp_rad_s", np)
    return Gd, NpTF(fn, fd, np.asarray(f.delay, float), loop.dt)


def sampled_loop_parts(G, P, loop):
    """(G_d, P_d, z^-d) of the flown loop L_d = G_d·P_d·z^-d: :func:`sampled_controller`, the ZOH
    plant (batched; its own delay rounded to samples) and the computation delay, as NpTF."""
    dt = loop.dt
    Gd, _ = sampled_controller(G, loop)
    p = as_np(P)
    pn, pd = K.zoh(p.num, p.den, dt, np)
    plant_delay = np.round(np.asarray(p.delay, float) / dt) * dt
    return (Gd, NpTF(pn, pd, plant_delay, dt),
            NpTF(np.array([1.0]), np.array([1.0]), np.asarray(loop.computation_delay_samples * dt), dt))
