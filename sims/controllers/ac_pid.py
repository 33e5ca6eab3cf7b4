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
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from sims.controllers.discrete import lowpass_alpha, match_dtypes


def _pytree(cls):
    return jax.tree_util.register_dataclass(dataclass(frozen=True)(cls))


@_pytree
class PIDGains:
    """AC_PID gains and filters (FLT* in Hz, 0 = no filter). Every field is a pytree leaf."""

    kp: jax.Array
    ki: jax.Array
    kd: jax.Array
    imax: jax.Array
    fltt_hz: jax.Array
    flte_hz: jax.Array
    fltd_hz: jax.Array
    ff: jax.Array

    @staticmethod
    def make(kp, ki, kd, imax, fltt_hz=0.0, flte_hz=0.0, fltd_hz=0.0, ff=0.0) -> "PIDGains":
        f = lambda v: jnp.asarray(v, dtype=float)
        return PIDGains(f(kp), f(ki), f(kd), f(imax), f(fltt_hz), f(flte_hz), f(fltd_hz), f(ff))


@_pytree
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
