"""Jerk-limited S-curve waypoint planner in the spirit of ArduPilot's SCurve / AC_WPNav (AUTO mode).

Each straight leg is a rest-to-rest 7-phase constant-jerk profile with limits ``speed`` (m/s),
``accel`` (m/s²) and ``jerk`` (m/s³): jerk +J, 0, -J (accelerate), cruise, -J, 0, +J (brake).
Short legs never reach ``accel`` (phases 2 and 6 vanish) or ``speed`` (phase 4 vanishes); the
peak speed then solves ``L = v_p·T_a(v_p)`` in closed form (see :func:`leg_phases`).

Corners (``corner="blend"``, ArduPilot's "fast waypoint"): the next leg, itself planned from
rest to rest, is started while the current one is still braking and the two are *superposed*
(SCurve::advance_target_along_track adds prev_leg's remaining displacement to this leg's).
The next leg starts at the first check tick at which (a) the current leg is braking, (b) its
remaining time is at most the next leg's acceleration time, and (c) at the turn mid point
(half the remaining time ahead) the position is within ``radius`` (WPNAV_RADIUS) of the
waypoint, the speed is at most the smaller leg speed and the horizontal acceleration at most
``accel_corner`` (WPNAV_ACCEL_C, 0 → 2·WPNAV_ACCEL). Conditions use ≤ (ArduPilot uses <, which
only delays the start by one tick). Collinear legs with equal limits then blend into constant
speed; a 90° corner with equal limits peaks at √2 times the leg's acceleration. ``"stop"``
stops at every waypoint (the limits then hold exactly everywhere).

Differences from ArduPilot (documented simplifications): constant-jerk phases instead of
ArduPilot's raised-cosine (snap-limited) jerk pulses; no vertical/horizontal split of the limits
beyond :func:`kinematic_limit`; no closed-loop time scaling (AC_WPNav's ``track_dt_scalar``
slows the S-curve clock when the vehicle lags: the reference here is a pure function of t).

Planning is NumPy at build time (static); :meth:`SCurveTrajectory.at` is pure JAX (one
``searchsorted`` and a cubic), jit/vmap friendly, and returns :class:`sims.controllers.base.Reference`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import require
from sims.controllers.base import Reference

# ArduCopter 4.x library defaults (AC_WPNav) not carried in the ArduCopter params dict.
WPNAV_JERK_M_S3 = 1.0        # WPNAV_JERK default, m/s³
WPNAV_RADIUS_M = 2.0         # WPNAV_RADIUS default 200 cm
_SIGNS = (1.0, 0.0, -1.0, 0.0, -1.0, 0.0, 1.0)   # jerk sign of the 7 phases


def accel_time(v: float, a: float, j: float) -> float:
    """Time (s) to go from rest to speed ``v`` with accel limit ``a`` and jerk limit ``j``."""
    return 2.0 * math.sqrt(v / j) if v <= a * a / j else v / a + a / j


def leg_phases(length: float, speed: float, accel: float, jerk: float) -> np.ndarray:
    """Durations (7,) s of the rest-to-rest constant-jerk profile over ``length`` m.

    Full-speed legs (``length ≥ v·T_a(v)``) cruise for ``(L - v·T_a)/v``; otherwise the peak
    speed is ``(L·√J/2)^(2/3)`` when ``L ≤ 2A³/J²`` (accel never reached) and else
    ``A·(√(A²/J² + 4L/A) - A/J)/2`` (root of ``v²/A + v·A/J = L``).
    """
    L, v, a, j = float(length), float(speed), float(accel), float(jerk)
    if L <= 0.0:
        return np.zeros(7)
    if L >= v * accel_time(v, a, j):
        vp = v
        tc = (L - v * accel_time(v, a, j)) / v
    else:
        tc = 0.0
        vp = (L * math.sqrt(j) / 2.0) ** (2.0 / 3.0) if L <= 2.0 * a ** 3 / j ** 2 else \
            a * (math.sqrt(a * a / (j * j) + 4.0 * L / a) - a / j) / 2.0
    if vp <= a * a / j:
        tj, ta = math.sqrt(vp / j), 0.0
    else:
        tj, ta = a / j, vp / a - a / j
    return np.array([tj, ta, tj, tc, tj, ta, tj])


def kinematic_limit(direction, max_xy: float, max_up: float, max_down: float) -> float:
    """ArduPilot's ``kinematic_limit``: the largest magnitude along ``direction`` (z up) whose
    horizontal part is ≤ ``max_xy`` and vertical part ≤ ``max_up`` (climb) / ``max_down``."""
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    xy = math.hypot(d[0], d[1])
    zlim = max_up if d[2] > 0 else max_down
    if xy < 1e-12:
        return zlim
    if abs(d[2]) < 1e-12:
        return max_xy
    return max_xy / xy if abs(d[2] / xy) < zlim / max_xy else abs(zlim / d[2])


def _profile_knots(phases: np.ndarray, jerk: float):
    """Start times, (p, v, a) at each phase start and the phase jerks of a 1-D profile."""
    t = np.concatenate([[0.0], np.cumsum(phases)])
    js = jerk * np.asarray(_SIGNS)
    p, v, a = np.zeros(8), np.zeros(8), np.zeros(8)
    for k in range(7):
        h = phases[k]
        a[k + 1] = a[k] + js[k] * h
        v[k + 1] = v[k] + a[k] * h + js[k] * h * h / 2
        p[k + 1] = p[k] + v[k] * h + a[k] * h * h / 2 + js[k] * h ** 3 / 6
    return t, p, v, a, np.append(js, 0.0)


def _profile_eval(knots, tau):
    """(s, v, a, j) of a 1-D profile at times ``tau`` (array, s from the leg start; clipped)."""
    t, p, v, a, js = knots
    tau = np.clip(np.asarray(tau, float), 0.0, t[-1])
    k = np.clip(np.searchsorted(t, tau, side="right") - 1, 0, 7)
    h = tau - t[k]
    j = np.where(tau >= t[-1], 0.0, js[k])
    return (p[k] + v[k] * h + a[k] * h * h / 2 + j * h ** 3 / 6, v[k] + a[k] * h + j * h * h / 2,
            a[k] + j * h, j)


@dataclass(frozen=True)
class _Leg:
    start: np.ndarray      # (3,) m
    delta: np.ndarray      # (3,) m
    phases: np.ndarray     # (7,) s
    jerk: float
    speed: float           # planned speed limit along the leg (vel_max), m/s
    t0: float = 0.0        # start time, s

    @property
    def duration(self) -> float:
        return float(np.sum(self.phases))

    @property
    def accel_end(self) -> float:
        return float(np.sum(self.phases[:3]))

    @property
    def decel_start(self) -> float:
        return float(np.sum(self.phases[:4]))

    def knots(self):
        return _profile_knots(self.phases, self.jerk)

    def rel(self, tau):
        """World-frame displacement, velocity, acceleration, jerk (…, 3) at leg time ``tau``."""
        L = float(np.linalg.norm(self.delta))
        u = self.delta / L
        s, v, a, j = _profile_eval(self.knots(), tau)
        return tuple(np.multiply.outer(x, u) for x in (s, v, a, j))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SCurveTrajectory:
    """Piecewise-cubic reference: on [t0[k], t0[k+1]) position is the cubic with knot state
    (pos, vel, acc)[k] and constant jerk[k]. Times s, SI units; world frame z up."""

    t0: jax.Array          # (N,) knot times, strictly increasing, t0[0] = 0
    pos: jax.Array         # (N, 3)
    vel: jax.Array         # (N, 3)
    acc: jax.Array         # (N, 3)
    jerk: jax.Array        # (N, 3)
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
        return (p + h * (v + h * (a / 2 + h * j / 6)), v + h * (a + h * j / 2), a + h * j, j)

    def at(self, t) -> Reference:
        p, v, a, _ = self.state_at(t)
        z3 = jnp.zeros(3, p.dtype)
        return Reference(pos=p, vel=v, acc=a, yaw=self.yaw, euler=z3,
                         use_attitude_ref=jnp.zeros((), bool))


def _check_pos(name, v):
    require(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0,
            f"scurve.{name}", v, "a finite number > 0")


def plan_waypoints(start, waypoints, speed: float, accel: float, jerk: float = WPNAV_JERK_M_S3,
                   corner: str = "blend", radius: float = WPNAV_RADIUS_M,
                   accel_corner: float = 0.0, speed_up: float | None = None,
                   speed_down: float | None = None, accel_z: float | None = None,
                   start_hold_s: float = 0.0, end_hold_s: float = 0.0, yaw: float = 0.0,
                   check_dt: float = 0.0025, dtype=jnp.float32) -> SCurveTrajectory:
    """Plan ``start`` → each waypoint (m, z up) with the S-curve; see the module docstring.

    ``speed``/``accel`` are the horizontal limits (WPNAV_SPEED, WPNAV_ACCEL in SI); vertical
    limits ``speed_up``/``speed_down``/``accel_z`` default to the horizontal ones and combine by
    :func:`kinematic_limit`. ``accel_corner`` ≤ 0 means 2·``accel`` (WPNAV_ACCEL_C = 0).
    ``check_dt`` is the tick (s) at which the corner start condition is checked (400 Hz).
    """
    for k, v in (("speed", speed), ("accel", accel), ("jerk", jerk), ("check_dt", check_dt)):
        _check_pos(k, v)
    require(corner in ("blend", "stop"), "scurve.corner", corner, '"blend" or "stop"')
    require(isinstance(radius, (int, float)) and math.isfinite(radius) and radius >= 0,
            "scurve.radius", radius, "a finite number >= 0 (m)")
    for k, v in (("start_hold_s", start_hold_s), ("end_hold_s", end_hold_s)):
        require(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0, f"scurve.{k}", v,
                "a finite number >= 0 (s)")
    su = speed if speed_up is None else speed_up
    sd = speed if speed_down is None else speed_down
    az = accel if accel_z is None else accel_z
    for k, v in (("speed_up", su), ("speed_down", sd), ("accel_z", az)):
        _check_pos(k, v)
    ac = accel_corner if accel_corner > 0 else 2.0 * accel
    pos = np.asarray(start, float)
    require(pos.shape == (3,) and np.all(np.isfinite(pos)), "scurve.start", start,
            "3 finite numbers (m)")
    legs: list[_Leg] = []
    for i, w in enumerate(waypoints):
        w = np.asarray(w, float)
        require(w.shape == (3,) and np.all(np.isfinite(w)), f"scurve.waypoints[{i}]", w,
                "3 finite numbers (m)")
        d = w - pos
        L = float(np.linalg.norm(d))
        if L > 0.0:
            vm = kinematic_limit(d, speed, su, sd)
            am = kinematic_limit(d, accel, az, az)
            legs.append(_Leg(pos.copy(), d, leg_phases(L, vm, am, jerk), jerk, vm))
        pos = w
    require(len(legs) > 0 or start_hold_s + end_hold_s > 0, "scurve.waypoints", list(waypoints),
            "at least one waypoint away from the start, or a hold")
    t = float(start_hold_s)
    timed: list[_Leg] = []
    for i, lg in enumerate(legs):
        if i > 0 and corner == "blend":
            t = _blend_start(timed[-1], lg, radius, ac, az, check_dt)
        lg = _Leg(lg.start, lg.delta, lg.phases, lg.jerk, lg.speed, t)
        timed.append(lg)
        t = lg.t0 + lg.duration
    end = (timed[-1].t0 + timed[-1].duration if timed else start_hold_s) + end_hold_s
    return _tabulate(np.asarray(start, float), timed, end, yaw, dtype)


def _blend_start(prev: _Leg, nxt: _Leg, radius, accel_corner, accel_z, check_dt) -> float:
    """Start time of ``nxt`` when superposed on ``prev`` (ArduPilot's fast-waypoint test)."""
    T = prev.t0 + prev.duration
    first = prev.t0 + max(prev.decel_start, prev.duration - nxt.accel_end)
    n = int(math.ceil((T - first) / check_dt)) + 1
    cand = np.minimum(first + check_dt * np.arange(n), T)
    rem = T - cand
    pp, pv, pa, _ = prev.rel(cand - prev.t0 + rem / 2)
    npos, nv, na, _ = nxt.rel(rem / 2)
    turn_pos = pp - prev.delta + npos
    turn_vel = pv + nv
    turn_acc = pa + na
    tol = 1 + 1e-9
    ok = (np.linalg.norm(turn_pos, axis=1) <= radius * tol) & \
        (np.linalg.norm(turn_vel, axis=1) <= min(prev.speed, nxt.speed) * tol) & \
        (np.linalg.norm(turn_acc[:, :2], axis=1) <= accel_corner * tol) & \
        (np.abs(turn_acc[:, 2]) <= accel_z * tol)
    ok[-1] = True                      # rem = 0: the ordinary (stopped) hand-over
    return float(cand[int(np.argmax(ok))])


def _tabulate(start, legs, end, yaw, dtype) -> SCurveTrajectory:
    """Sum of the legs as one piecewise-cubic table (exact: sums of cubics are cubics)."""
    knots = {0.0, float(end)}
    for lg in legs:
        knots.update((lg.t0 + np.concatenate([[0.0], np.cumsum(lg.phases)])).tolist())
    tk = np.array(sorted(knots))
    tk = tk[np.concatenate([[True], np.diff(tk) > 1e-12])]
    P = np.tile(start, (tk.size, 1))
    V, A, J = (np.zeros((tk.size, 3)) for _ in range(3))
    for lg in legs:
        tau = tk - lg.t0
        s, v, a, _ = lg.rel(tau)
        P += s
        V += v
        A += a
        # the jerk on [tk[k], tk[k+1]) is the value just after the knot
        mid = np.append((tk[:-1] + tk[1:]) / 2, tk[-1] + 1.0) - lg.t0
        inside = (mid > 0) & (mid < lg.duration)
        J += np.where(inside[:, None], lg.rel(mid)[3], 0.0)
    arrival = np.array([lg.t0 + lg.duration for lg in legs])
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return SCurveTrajectory(f(tk), f(P), f(V), f(A), f(J), f(yaw), f(arrival), f(end))


def square_scurve_reference(settings: dict, jerk: float = WPNAV_JERK_M_S3,
                            radius: float = WPNAV_RADIUS_M, corner: str = "blend",
                            dtype=jnp.float32) -> SCurveTrajectory:
    """The ``square`` scenario's path (sims.scenarios settings) planned as ArduPilot AUTO would."""
    from sims.trajectory import square_waypoints
    s = settings
    return plan_waypoints((0.0, 0.0, s["z_m"]), square_waypoints(s["side_m"], s["z_m"]),
                          s["speed_m_s"], s["accel_m_s2"], jerk, corner=corner, radius=radius,
                          start_hold_s=s["start_hold_s"], end_hold_s=s["end_hold_s"], dtype=dtype)
