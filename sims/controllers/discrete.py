"""Small discrete-time building blocks shared by the attitude and baseline controllers.

Everything is ``jax.numpy`` and differentiable in the coefficients; the filters are plain
recurrences. (The Tustin map is :func:`qftjax.linear.kernels.tustin`, shared with the verifier.)

* :func:`lowpass_alpha` is ArduPilot's first-order low-pass coefficient
  ``alpha = dt / (dt + 1/(2π f_c))`` (alpha = 1, i.e. no filtering, for f_c ≤ 0).
* :func:`sqrt_controller` is ArduPilot's AP_Math ``sqrt_controller``.
* :func:`limit_length` and :func:`limit_accel_xy` are AP_Math's ``Vector2::limit_length`` and
  ``limit_accel_xy`` (control.cpp).
* :func:`safe_norm` is the Euclidean length over the last axis with a zero (finite) gradient at
  the zero vector, where ``jnp.linalg.norm``'s gradient is NaN.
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


def inv_sqrt_controller(output, p, d_max):
    """ArduPilot ``inv_sqrt_controller(output, p, D_max)`` (AP_Math/control.cpp): the error at
    which :func:`sqrt_controller` (same ``p`` and limit) returns ``output``. Branches: p = 0 ->
    output²/(2·D_max); D_max <= 0 -> output/p (0 when p is 0 too); |output| < D_max/p -> output/p;
    else sign(output)·(D_max/(2p²) + output²/(2·D_max))."""
    output, p, d_max = _float(output), _float(p), _float(d_max)
    d_on, p_on = d_max > 0, p != 0
    d_s, p_s = jnp.where(d_on, d_max, 1.0), jnp.where(p_on, p, 1.0)
    linear = output / p_s
    stopping = jnp.sign(output) * (0.5 * d_s / p_s ** 2 + output ** 2 / (2.0 * d_s))
    both = jnp.where(jnp.abs(output) < d_s / p_s, linear, stopping)
    return jnp.where(d_on, jnp.where(p_on, both, output ** 2 / (2.0 * d_s)),
                     jnp.where(p_on, linear, 0.0))


def safe_norm(v):
    """Euclidean length over the last axis, with a finite (zero) gradient at the zero vector."""
    n2 = jnp.sum(v ** 2, axis=-1)
    pos = n2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, n2, 1.0)), 0.0)


def limit_length(v, max_length):
    """AP_Math ``Vector2::limit_length``: scale ``v`` down to ``max_length`` when it is longer
    (and non-zero). Returns (vector, limited)."""
    v = _float(v)
    n = safe_norm(v)
    limited = (n > max_length) & (n > 0)
    scale = jnp.where(limited, max_length / jnp.where(limited, n, 1.0), 1.0)
    return v * scale[..., None], limited


def limit_accel_xy(vel, accel, accel_max):
    """AP_Math ``limit_accel_xy(vel, accel, accel_max)`` (control.cpp), on (2,) vectors.

    When ``|accel| > accel_max > 0``: with ``vel`` exactly zero a plain length limit; otherwise the
    cross-track part (perpendicular to ``vel``) is kept up to ``accel_max`` and the along-track part
    is shortened to the remaining ``sqrt(accel_max² - |cross|²)`` (zero when the cross-track part
    alone reaches the limit). Returns (accel, limited).
    """
    vel, accel, accel_max = _float(vel), _float(accel), _float(accel_max)
    am_on = accel_max > 0
    am = jnp.where(am_on, accel_max, 1.0)
    over = am_on & (jnp.sum(accel ** 2, axis=-1) > am ** 2)
    simple, _ = limit_length(accel, am)
    vn = safe_norm(vel)
    moving = vn > 0
    u = vel / jnp.where(moving, vn, 1.0)[..., None]
    a_dir = jnp.sum(u * accel, axis=-1)
    cross, cross_lim = limit_length(accel - u * a_dir[..., None], am)
    a_dir_max = _safe_sqrt(am ** 2 - jnp.sum(cross ** 2, axis=-1))
    a_dir = jnp.where(cross_lim, 0.0, jnp.clip(a_dir, -a_dir_max, a_dir_max))
    shaped = cross + u * a_dir[..., None]
    out = jnp.where(over[..., None], jnp.where(moving[..., None], shaped, simple), accel)
    return out, over
