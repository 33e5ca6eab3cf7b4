"""Small discrete-time building blocks shared by the attitude and baseline controllers.

Everything is ``jax.numpy`` and differentiable in the coefficients: the Tustin map is done by
polynomial algebra (no root finding), and the filters are plain recurrences.

* :func:`tustin` maps a continuous transfer function (descending powers of s) to a discrete one
  (descending powers of z) by s = c·(z-1)/(z+1), c = 2/T, or c = ω_p/tan(ω_p·T/2) with prewarping
  at ω_p rad/s (the continuous and discrete responses then agree exactly at ω_p).
* :func:`lowpass_alpha` is ArduPilot's first-order low-pass coefficient
  ``alpha = dt / (dt + 1/(2π f_c))`` (alpha = 1, i.e. no filtering, for f_c ≤ 0).
* :func:`sqrt_controller` is ArduPilot's AP_Math ``sqrt_controller``.
"""
from __future__ import annotations

import math

import jax.numpy as jnp


def tustin_constant(dt: float, prewarp_rad_s=None):
    """The constant c of the bilinear map s = c·(z-1)/(z+1) (2/dt, or prewarped; ω_p ≤ 0 = off)."""
    if prewarp_rad_s is None:
        return 2.0 / dt
    w = _float(prewarp_rad_s)
    ws = jnp.where(w > 0, w, 1.0)
    return jnp.where(w > 0, ws / jnp.tan(ws * dt / 2.0), 2.0 / dt)


def match_dtypes(new, old):
    """Cast every leaf of ``new`` to the dtype of the matching leaf of ``old`` (scan carries)."""
    import jax
    return jax.tree_util.tree_map(lambda n, o: jnp.asarray(n).astype(jnp.asarray(o).dtype),
                                  new, old)


def _float(x):
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(float)


def _polypow(p, n: int):
    out = jnp.ones(1, p.dtype)
    for _ in range(n):
        out = jnp.convolve(out, p)
    return out


def tustin(num, den, dt: float, prewarp_rad_s=None):
    """Discretise ``num(s)/den(s)`` by the bilinear (Tustin) map; returns (num_z, den_z).

    Coefficients in descending powers; the result is normalised so that ``den_z[0] == 1`` and both
    have length ``max(len(num), len(den))`` (the discrete TF is proper even when the continuous one
    has equal degrees). Requires deg(num) ≤ deg(den).
    """
    num = jnp.atleast_1d(_float(num))
    den = jnp.atleast_1d(_float(den))
    dtype = jnp.result_type(num, den)
    n = max(num.shape[0], den.shape[0]) - 1
    c = tustin_constant(dt, prewarp_rad_s)
    zm1 = jnp.array([1.0, -1.0], dtype)
    zp1 = jnp.array([1.0, 1.0], dtype)

    def mapped(p):
        deg = p.shape[0] - 1
        acc = jnp.zeros(n + 1, dtype)
        for i in range(deg + 1):           # coefficient p[deg - i] multiplies s^i
            term = p[deg - i] * c ** i * jnp.convolve(_polypow(zm1, i), _polypow(zp1, n - i))
            acc = acc + term
        return acc

    nz, dz = mapped(num), mapped(den)
    return nz / dz[0], dz / dz[0]


def lowpass_alpha(dt: float, cutoff_hz):
    """ArduPilot ``calc_lowpass_alpha_dt``: dt/(dt + 1/(2π f_c)); 1 (pass-through) for f_c ≤ 0."""
    fc = _float(cutoff_hz)
    rc = 1.0 / (2.0 * math.pi * jnp.where(fc > 0, fc, 1.0))
    return jnp.where(fc > 0, dt / (dt + rc), 1.0)


def _safe_sqrt(x):
    xs = jnp.where(x > 0, x, 1.0)
    return jnp.where(x > 0, jnp.sqrt(xs), 0.0)


def sqrt_controller(error, p, second_ord_lim, dt: float | None):
    """ArduPilot ``sqrt_controller(error, p, second_ord_lim, dt)`` (AP_Math/control.cpp).

    Linear ``p·error`` near zero, ``sqrt(2·lim·(|e| - lim/(2p²)))`` beyond ``lim/p²``; no limit
    when ``second_ord_lim ≤ 0``; finally clipped to ``|error|/dt`` so one step never overshoots.
    """
    error = _float(error)
    p = _float(p)
    lim = _float(second_ord_lim)
    lim_on = lim > 0
    p_on = p != 0
    lim_s = jnp.where(lim_on, lim, 1.0)
    p_s = jnp.where(p_on, p, 1.0)
    linear_dist = jnp.where(p_on, lim_s / p_s ** 2, 0.0)
    mag = jnp.abs(error)
    root = _safe_sqrt(2.0 * lim_s * (mag - linear_dist / 2.0))
    sqrt_branch = jnp.where(mag > linear_dist, jnp.sign(error) * root, error * p)
    rate = jnp.where(lim_on, sqrt_branch, error * p)
    if dt is not None and dt > 0:
        rate = jnp.clip(rate, -mag / dt, mag / dt)
    return rate
