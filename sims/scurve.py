"""ArduPilot's SCurve / AC_WPNav (AUTO mode) waypoint reference: raised-cosine jerk S-curves.

Each straight leg is SCurve's 23-segment path (SCurve::add_segments, ported in SI units, float64):
segment 0 the start, 1–7 the acceleration S-curve, 8–14 the (empty) speed-change S-curve, 15 the
cruise, 16–22 the deceleration S-curve. An S-curve is two *jerk pulses* around a constant-
acceleration stretch: ``add_segments_jerk(tj, Jm, t2)`` (jerk rises as a raised cosine
``Jm/2·(1 − cos(π τ/tj))`` over ``tj``, holds ``Jm`` for ``t2``, falls as
``Jm/2·(1 + cos(π τ/tj))`` over ``tj``), constant acceleration for ``t4``, then
``add_segments_jerk(tj, −Jm, t6)``. ``tj``, ``Jm``, ``t2``, ``t4``, ``t6`` come from
SCurve::calculate_path (:func:`calculate_path`, a literal port): ``tj = π·Jm/(2·Sm)`` from the
jerk limit ``Jm`` and snap limit ``Sm``, peak acceleration ``Am = Jm·(tj + t2)`` the smallest of
the accel limit, the speed limit's (``Am·(tj + Am/Jm) = Vm``) and half the leg length's (a cubic);
very small limits shorten ``tj`` instead. The acceleration S-curve takes ``4·tj + t2 + t4 + t6``
and covers ``V·(4tj + t2 + t4 + t6)/2`` (V the speed reached); a leg that reaches ``Vm`` therefore lasts
``L/Vm + 4tj + t2 + t4 + t6``. Within a segment p, v, a are SCurve's closed forms
(calc_javp_for_segment_{const,incr,decr}_jerk); segment end states are add_segment_*'s.

Limits as AC_WPNav passes them: ``speed``/``accel`` horizontal (WPNAV_SPEED/WPNAV_ACCEL), combined
with the vertical ones by :func:`kinematic_limit`; ``jerk`` as given (AC_WPNav uses
``min(WPNAV_JERK, ATC_RATE_R/P_MAX·g)``, the rate limits 0 = off by default: WPNAV_JERK); snap
:func:`scurve_snap` (AC_WPNav::calc_scurve_jerk_and_snap:
``0.5·min(J·π/(2·max(ATC_INPUT_TC, 0.1)), min(ATC_ACCEL_R_MAX, ATC_ACCEL_P_MAX)·g)``; with the
ArduCopter defaults and J = 1 m/s³: 5.236 m/s⁴, i.e. ``tj = 2·ATC_INPUT_TC = 0.3 s``).

Corners (``corner="blend"``, ArduPilot's "fast waypoint"): the next leg, itself planned from rest
to rest, is started while the current one is still braking and the two are *superposed*
(SCurve::advance_target_along_track adds prev_leg's remaining displacement to this leg's).
The next leg starts at the first check tick at which (a) the current leg is braking (its time
≥ time_decel_start), (b) its remaining time is at most the next leg's time_accel_end, and (c) at
the turn mid point (half the remaining time ahead) the position is within ``radius``
(WPNAV_RADIUS) of the waypoint, the speed at most the smaller leg speed and the horizontal
acceleration at most ``accel_corner`` (WPNAV_ACCEL_C, 0 → 2·WPNAV_ACCEL). The first tick is the
first instant (a) and (b) hold, later ones ``check_dt`` apart; conditions use ≤ where ArduPilot
uses < on its 400 Hz clock (the continuous-time limit: the firmware starts the next leg within
one tick of this, and on collinear legs, where the mid-point speed is exactly the leg speed at
the first instant, one tick later). Collinear legs with equal limits then blend into constant
speed; a 90° corner with equal limits peaks at √2 times the leg's peak acceleration. ``"stop"``
stops at every waypoint (the limits then hold exactly everywhere).

Not modelled (documented simplifications): SCurve::set_speed_max / set_origin_speed_max (speed
changes in flight, spline neighbours); SCurve's float32 arithmetic (this is float64);
``vel_dt_scalar`` (pause/terrain; 1 in a plain AUTO flight). The reference here is a pure function
of its clock; AC_WPNav's closed-loop time scaling (``_track_dt_scalar``: the clock slows when the
vehicle lags) is the flying stack's: the rollout reads the table at the clock that
``ArduPositionController.path_clock_rate`` advances (sims/rollout/tick.py ``advance_path``).

Planning is NumPy at build time (static; :mod:`sims.scurve_plan`, no JAX, its names re-exported
here); :meth:`SCurveTrajectory.at` is pure JAX (one ``searchsorted``, a cubic and K sine/cosine
terms), jit/vmap friendly, and returns :class:`sims.controllers.base.Reference`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from sims.controllers.base import Reference
from sims.scurve_plan import (  # re-exported: the NumPy planning (no JAX)
    ATC_ACCEL_RP_MAX_CDSS,
    ATC_INPUT_TC_S,
    CONST,
    DECR,
    GRAVITY_MSS,
    INCR,
    N_SEG,
    SEG_ACCEL_END,
    SEG_CONST,
    SEG_DECEL_END,
    SEG_INIT,
    SEG_SPEED_CHANGE_END,
    WPNAV_JERK_M_S3,
    WPNAV_RADIUS_M,
    calculate_path,
    kinematic_limit,
    knot_table,
    leg_eval,
    leg_phases,
    leg_segments,
    plan_legs,
    scurve_snap,
    square_plan,
)

if TYPE_CHECKING:
    from sims.scenarios import ScenarioSettings
    from sims.scurve_plan import Leg


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SCurveTrajectory:
    """Piecewise reference: on [t0[k], t0[k+1]), with h = t − t0[k], the jerk is
    ``jerk[k] + Σ_m (cos_c[k,m]·cos(beta[k,m]·h) + sin_c[k,m]·sin(beta[k,m]·h))`` (the legs'
    raised-cosine pulses there, m < K, unused slots zero) and position, velocity, acceleration
    its exact integrals from the knot state (pos, vel, acc)[k]. Times s, SI units; world z up."""

    t0: jax.Array          # (N,) knot times, strictly increasing, t0[0] = 0
    pos: jax.Array         # (N, 3)
    vel: jax.Array         # (N, 3)
    acc: jax.Array         # (N, 3)
    jerk: jax.Array        # (N, 3) constant part of the jerk on each interval
    cos_c: jax.Array       # (N, K, 3)
    sin_c: jax.Array       # (N, K, 3)
    beta: jax.Array        # (N, K) rad/s (π/tj; 1 in unused slots)
    yaw: jax.Array         # () rad
    arrival: jax.Array     # (W,) s: time each waypoint's leg ends (blend: the leg's own end)
    end: jax.Array         # () s total duration

    @property
    def duration(self) -> float:
        return float(self.end)

    def state_at(self, t):
        """(pos, vel, acc, jerk), each (3,), at time ``t`` s (held at rest outside [0, end])."""
        t = jnp.asarray(t, self.t0.dtype)
        i = jnp.clip(jnp.searchsorted(self.t0, t, side="right") - 1, 0, self.t0.shape[0] - 1)
        h = jnp.maximum(t - self.t0[i], 0.0)
        p, v, a, j = self.pos[i], self.vel[i], self.acc[i], self.jerk[i]
        b = self.beta[i][:, None]                      # (K, 1)
        C, S = self.cos_c[i], self.sin_c[i]            # (K, 3)
        x = b * h
        s, c = jnp.sin(x), jnp.cos(x)
        omc = 2.0 * jnp.sin(x / 2) ** 2                # 1 − cos x without cancellation
        jt = j + jnp.sum(C * c + S * s, axis=0)
        at = a + h * j + jnp.sum((C * s + S * omc) / b, axis=0)
        vt = v + h * (a + h * j / 2) + jnp.sum((C * omc + S * (x - s)) / b ** 2, axis=0)
        pt = (p + h * (v + h * (a / 2 + h * j / 6))
              + jnp.sum((C * (x - s) + S * (x * x / 2 - omc)) / b ** 3, axis=0))
        return pt, vt, at, jt

    def at(self, t) -> Reference:
        p, v, a, _ = self.state_at(t)
        z3 = jnp.zeros(3, p.dtype)
        return Reference(pos=p, vel=v, acc=a, yaw=self.yaw, euler=z3,
                         use_attitude_ref=jnp.zeros((), bool))


def plan_waypoints(start, waypoints, speed: float, accel: float, jerk: float = WPNAV_JERK_M_S3,
                   corner: str = "blend", radius: float = WPNAV_RADIUS_M,
                   accel_corner: float = 0.0, speed_up: float | None = None,
                   speed_down: float | None = None, accel_z: float | None = None,
                   start_hold_s: float = 0.0, end_hold_s: float = 0.0, yaw: float = 0.0,
                   check_dt: float = 0.0025, dtype=jnp.float32,
                   snap: float | None = None) -> SCurveTrajectory:
    """Plan ``start`` → each waypoint (m, z up) with the S-curve; see the module docstring.

    ``speed``/``accel`` are the horizontal limits (WPNAV_SPEED, WPNAV_ACCEL in SI); vertical
    limits ``speed_up``/``speed_down``/``accel_z`` default to the horizontal ones and combine by
    :func:`kinematic_limit`. ``accel_corner`` ≤ 0 means 2·``accel`` (WPNAV_ACCEL_C = 0).
    ``check_dt`` is the tick (s) at which the corner start condition is checked (400 Hz).
    ``jerk`` is the S-curve jerk (m/s³), ``snap`` (m/s⁴) None → :func:`scurve_snap` (jerk) with
    the ArduCopter defaults ATC_INPUT_TC 0.15 s, ATC_ACCEL_R/P_MAX 110000 cdeg/s².
    """
    legs, end = plan_legs(start, waypoints, speed, accel, jerk, corner=corner, radius=radius,
                          accel_corner=accel_corner, speed_up=speed_up, speed_down=speed_down,
                          accel_z=accel_z, start_hold_s=start_hold_s, end_hold_s=end_hold_s,
                          check_dt=check_dt, snap=snap)
    return _tabulate(np.asarray(start, float), legs, end, yaw, dtype)


def _tabulate(start, legs: list[Leg], end: float, yaw, dtype) -> SCurveTrajectory:
    """Sum of the legs as one table of knot states and per-interval jerk terms (exact)."""
    tk, P, V, A, J, Cc, Sc, B, arrival = knot_table(start, legs, end)
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return SCurveTrajectory(f(tk), f(P), f(V), f(A), f(J), f(Cc), f(Sc), f(B), f(yaw),
                            f(arrival), f(end))


def square_scurve_reference(settings: ScenarioSettings | Mapping[str, Any], jerk: float = WPNAV_JERK_M_S3,
                            radius: float = WPNAV_RADIUS_M, corner: str = "blend",
                            dtype=jnp.float32, snap: float | None = None) -> SCurveTrajectory:
    """The ``square`` scenario's path (sims.scenarios settings) planned as ArduPilot AUTO would."""
    legs, end = square_plan(settings, jerk, radius, corner, snap)
    return _tabulate(np.asarray((0.0, 0.0, settings["z_m"]), float), legs, end, 0.0, dtype)


__all__ = ["ATC_ACCEL_RP_MAX_CDSS", "ATC_INPUT_TC_S", "CONST", "DECR", "GRAVITY_MSS", "INCR", "N_SEG",
           "SEG_ACCEL_END", "SEG_CONST", "SEG_DECEL_END", "SEG_INIT", "SEG_SPEED_CHANGE_END", "WPNAV_JERK_M_S3",
           "WPNAV_RADIUS_M", "SCurveTrajectory", "calculate_path", "kinematic_limit", "leg_eval", "leg_phases",
           "leg_segments", "plan_waypoints", "scurve_snap", "square_scurve_reference"]
