"""Small discrete-time building blocks shared by the attitude and baseline controllers.

Everything is ``jax.numpy`` and differentiable in the coefficients; the filters are plain
recurrences. (The Tustin map is :func:`qftjax.linear.kernels.tustin`, shared with the verifier.)

* :func:`lowpass_alpha` is ArduPilot's first-order low-pass coefficient
  ``alpha = dt / (dt + 1/(2π f_c))`` (alpha = 1, i.e. no filtering, for f_c ≤ 0).
* :func:`sqrt_controller` is ArduPilot's AP_Math ``sqrt_controller``.
"""
from __future__ import annotations

import math

import jax.numpy as jnp


def match_dtypes(new, old):
    """Cast every leaf of ``new`` to the dtype of the matching leaf of ``old`` (scan carries)."""
    import jax
    return jax.tree_util.tree_map(lambda n, o: jnp.asarray(n).astype(jnp.asarray(o).dtype),
                                  new, old)


def _float(x):
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(float)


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
