"""ArduPilot's ``AC_PID`` (4.x semantics), as a pure differentiable function.

One update with target ``t``, measurement ``y`` and step ``dt``::

    t_f  += alpha(FLTT)·(t - t_f)                 target filter
    e_f  += alpha(FLTE)·((t_f - y) - e_f)         error filter
    d_f  += alpha(FLTD)·((e_f - e_f_prev)/dt - d_f)   derivative filter
    I    += KI·e_f·dt   unless ``limit`` and the error would grow |I|;  I clipped to ±IMAX
    out   = KP·e_f + I + KD·d_f + FF·t_f

The first update after :func:`pid_init` resets the filters to the current input (ArduPilot's
``_flags._reset_filter``), so a non-zero initial error gives no derivative kick. ``alpha`` is
:func:`sims.controllers.discrete.lowpass_alpha`. Units are whatever the caller uses (ArduPilot
uses rad/s in, normalised motor units out for the rate loops).

Also here: :func:`pid_basic_step` (``AC_PID_Basic``: no target filter, one-sided integrator
limits ``limit_neg`` / ``limit_pos``; AC_PosControl's vertical velocity loop) and
:func:`pid2d_step` (``AC_PID_2D``: the horizontal velocity loop on (2,) vectors, IMAX the
integrator's length, growth along a limit vector stopped by :func:`pid2d_update_i`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from sims.controllers.base import pytree
from sims.controllers.discrete import (
    limit_length,
    lowpass_alpha,
    match_dtypes,
    safe_norm,
)

Gain = float | jax.Array   # a gain leaf: a Python float (ArduCopterParams presets), an array or a tracer


@pytree
class PIDGains:
    """AC_PID gains and filters (FLT* in Hz, 0 = no filter). Every field is a pytree leaf."""

    kp: Gain
    ki: Gain
    kd: Gain
    imax: Gain
    fltt_hz: Gain
    flte_hz: Gain
    fltd_hz: Gain
    ff: Gain

    @staticmethod
    def make(kp, ki, kd, imax, fltt_hz=0.0, flte_hz=0.0, fltd_hz=0.0, ff=0.0) -> "PIDGains":
        f = lambda v: jnp.asarray(v, dtype=float)
        return PIDGains(f(kp), f(ki), f(kd), f(imax), f(fltt_hz), f(flte_hz), f(fltd_hz), f(ff))


@pytree
class PIDState:
    target: jax.Array
    error: jax.Array
    deriv: jax.Array
    integrator: jax.Array
    started: jax.Array     # bool: False until the first update (filter reset)


def pid_init(shape=()) -> PIDState:
    z = jnp.zeros(shape)
    return PIDState(z, z, z, z, jnp.zeros((), dtype=bool))


def pid_step(g: PIDGains, s: PIDState, target, meas, dt: float, limit=False):
    """One AC_PID ``update_all``; returns (output, new state). Broadcasts over array inputs."""
    target = jnp.asarray(target)
    meas = jnp.asarray(meas)
    a_t = lowpass_alpha(dt, g.fltt_hz)
    a_e = lowpass_alpha(dt, g.flte_hz)
    a_d = lowpass_alpha(dt, g.fltd_hz)
    t_f = jnp.where(s.started, s.target + a_t * (target - s.target), target)
    e_f = jnp.where(s.started, s.error + a_e * ((t_f - meas) - s.error), t_f - meas)
    raw_d = (e_f - s.error) / dt
    d_f = jnp.where(s.started, s.deriv + a_d * (raw_d - s.deriv), 0.0)
    limit = jnp.asarray(limit, dtype=bool)
    unwinding = ((s.integrator > 0) & (e_f < 0)) | ((s.integrator < 0) & (e_f > 0))
    grow = (~limit) | unwinding
    i_new = jnp.where(grow, s.integrator + e_f * g.ki * dt, s.integrator)
    i_new = jnp.clip(i_new, -g.imax, g.imax)
    i_new = jnp.where(g.ki != 0, i_new, 0.0)
    out = g.kp * e_f + i_new + g.kd * d_f + g.ff * t_f
    new = PIDState(t_f, e_f, d_f, i_new, jnp.ones((), dtype=bool))
    return out, match_dtypes(new, s)


# --------------------------------------------------------------------------------------------
# AC_PID_Basic (libraries/AC_PID/AC_PID_Basic.cpp): no target filter, separate limit directions
# --------------------------------------------------------------------------------------------

@pytree
class PIDBasicGains:
    """AC_PID_Basic (and AC_PID_2D) gains (FLTE/FLTD in Hz, 0 = no filter). Every field is a
    pytree leaf."""

    kp: Gain
    ki: Gain
    kd: Gain
    ff: Gain
    imax: Gain
    flte_hz: Gain
    fltd_hz: Gain

    @staticmethod
    def make(kp, ki=0.0, kd=0.0, ff=0.0, imax=0.0, flte_hz=0.0, fltd_hz=0.0) -> "PIDBasicGains":
        f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
        return PIDBasicGains(f(kp), f(ki), f(kd), f(ff), f(imax), f(flte_hz), f(fltd_hz))


@pytree
class PIDBasicState:
    error: jax.Array
    deriv: jax.Array
    integrator: jax.Array
    started: jax.Array     # bool: False until the first update (filter reset)


def pid_basic_init(shape=()) -> PIDBasicState:
    z = jnp.zeros(shape)
    return PIDBasicState(z, z, z, jnp.zeros((), dtype=bool))


def pid_basic_step(g: PIDBasicGains, s: PIDBasicState, target, meas, dt: float,
                   limit_neg=False, limit_pos=False):
    """One ``AC_PID_Basic::update_all(target, measurement, dt, limit_neg, limit_pos)``.

    ::

        e  += alpha(FLTE)·((t - y) - e)          (first update: e = t - y, d = 0)
        d  += alpha(FLTD)·((e - e_prev)/dt - d)
        I  += KI·e·dt, clipped to ±IMAX, unless (limit_neg and e < 0) or (limit_pos and e > 0);
              I = 0 when KI = 0
        out = KP·e + I + KD·d + FF·t
    """
    target = jnp.asarray(target)
    meas = jnp.asarray(meas)
    a_e = lowpass_alpha(dt, g.flte_hz)
    a_d = lowpass_alpha(dt, g.fltd_hz)
    e = jnp.where(s.started, s.error + a_e * ((target - meas) - s.error), target - meas)
    d = jnp.where(s.started, s.deriv + a_d * ((e - s.error) / dt - s.deriv), 0.0)
    limit_neg = jnp.asarray(limit_neg, dtype=bool)
    limit_pos = jnp.asarray(limit_pos, dtype=bool)
    hold = (limit_neg & (e < 0)) | (limit_pos & (e > 0))
    i_new = jnp.where(hold, s.integrator, jnp.clip(s.integrator + e * g.ki * dt, -g.imax, g.imax))
    i_new = jnp.where(g.ki != 0, i_new, 0.0)
    out = g.kp * e + i_new + g.kd * d + g.ff * target
    new = PIDBasicState(e, d, i_new, jnp.ones((), dtype=bool))
    return out, match_dtypes(new, s)


# --------------------------------------------------------------------------------------------
# AC_PID_2D (libraries/AC_PID/AC_PID_2D.cpp): vector PID, integrator limited along a direction
# --------------------------------------------------------------------------------------------

# AC_PID_2D has AC_PID_Basic's gains (IMAX: the length of the integrator vector)
PID2DGains = PIDBasicGains


@pytree
class PID2DState:
    error: jax.Array        # (2,)
    deriv: jax.Array        # (2,)
    integrator: jax.Array   # (2,)
    started: jax.Array      # () bool


def pid2d_init() -> PID2DState:
    z = jnp.zeros(2)
    return PID2DState(z, z, z, jnp.zeros((), dtype=bool))


def pid2d_update_i(integrator, error, ki, imax, dt: float, limit):
    """``AC_PID_2D::update_i``: add KI·e·dt; when that change points along ``limit``
    (ΔI·limit > 0) the integrator may turn but not grow in length; then limit its length to IMAX.
    (Since ArduPilot commit b7801947 "let I term change direction but not grow when limited",
    2021; before it the whole change was dropped.)"""
    delta = error * ki * dt
    length = safe_norm(integrator)
    i_new = integrator + delta
    shorten = jnp.sum(delta * limit, axis=-1) > 0
    i_lim, _ = limit_length(i_new, length)
    i_new = jnp.where(shorten[..., None], i_lim, i_new)
    i_new, _ = limit_length(i_new, imax)
    return i_new


def pid2d_step(g: PID2DGains, s: PID2DState, target, meas, dt: float, limit):
    """One ``AC_PID_2D::update_all(target, measurement, dt, limit)`` on (2,) vectors::

        e  += alpha(FLTE)·((t - y) - e)          (first update: e = t - y, d = 0)
        d  += alpha(FLTD)·((e - e_prev)/dt - d)
        I   = pid2d_update_i(I, e, KI, IMAX, dt, limit)
        out = KP·e + I + KD·d + FF·t
    """
    target = jnp.asarray(target)
    meas = jnp.asarray(meas)
    a_e = lowpass_alpha(dt, g.flte_hz)
    a_d = lowpass_alpha(dt, g.fltd_hz)
    e = jnp.where(s.started, s.error + a_e * ((target - meas) - s.error), target - meas)
    d = jnp.where(s.started, s.deriv + a_d * ((e - s.error) / dt - s.deriv), 0.0)
    i_new = pid2d_update_i(s.integrator, e, g.ki, g.imax, dt, jnp.asarray(limit))
    out = g.kp * e + i_new + g.kd * d + g.ff * target
    new = PID2DState(e, d, i_new, jnp.ones((), dtype=bool))
    return out, match_dtypes(new, s)
