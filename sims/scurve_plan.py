"""ArduPilot's SCurve / AC_WPNav (AUTO mode) waypoint planning in NumPy, without JAX: the legs'
23-segment S-curve tables, the corner blending, the knot table and the square mission's
waypoints. :mod:`sims.scurve` (which describes the model and re-exports these names) turns the
plan into the JAX reference :class:`sims.scurve.SCurveTrajectory`; the config check reads a
mission's length from :func:`plan_legs` without building it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qftjax.errors import finite_number, require

# ArduCopter 4.x library defaults (AC_WPNav, AC_AttitudeControl) as plain constants here (not read
# from ArduCopterParams, sims/controllers/ardu_params.py).
WPNAV_JERK_M_S3 = 1.0        # WPNAV_JERK default, m/s³
WPNAV_RADIUS_M = 2.0         # WPNAV_RADIUS default 200 cm
ATC_INPUT_TC_S = 0.15        # ATC_INPUT_TC default, s
ATC_ACCEL_RP_MAX_CDSS = 110000.0   # ATC_ACCEL_R_MAX / ATC_ACCEL_P_MAX default, cdeg/s²
GRAVITY_MSS = 9.80665
_FLT_EPS = 1.1920929e-07     # FLT_EPSILON: ArduPilot's is_zero / is_positive / is_negative

# SCurve segment indices and types
SEG_INIT, SEG_ACCEL_END, SEG_SPEED_CHANGE_END, SEG_CONST, SEG_DECEL_END = 0, 7, 14, 15, 22
N_SEG = 23
CONST, INCR, DECR = 0, 1, 2  # SegmentType::CONSTANT_JERK, POSITIVE_JERK, NEGATIVE_JERK


# --- ArduPilot's scalar helpers (AP_Math) ------------------------------------------------------
def _is_pos(x):
    return x >= _FLT_EPS


def _is_neg(x):
    return x <= -_FLT_EPS


def _is_zero(x):
    return abs(x) < _FLT_EPS


def _MIN(a, b):
    return a if a < b else b


def _MAX(a, b):
    return a if a > b else b


def _safe_sqrt(v):
    return math.sqrt(v) if v >= 0 else 0.0          # NaN → 0 as well


def _powf(x, e):
    """C powf for a non-integer exponent: NaN for a negative (or NaN) base."""
    return x ** e if x >= 0 else math.nan


def scurve_snap(jerk: float = WPNAV_JERK_M_S3, input_tc: float = ATC_INPUT_TC_S,
                accel_rp_max_cdss: float = ATC_ACCEL_RP_MAX_CDSS) -> float:
    """AC_WPNav::calc_scurve_jerk_and_snap's snap limit (m/s⁴) for the S-curve jerk ``jerk``
    (m/s³): ``0.5·min(J·π/(2·max(ATC_INPUT_TC, 0.1)), min(ATC_ACCEL_R/P_MAX)·g)`` (the accel term
    only when positive; ATC_ACCEL_*_MAX in cdeg/s²)."""
    snap = jerk * math.pi / (2.0 * max(input_tc, 0.1))
    acc = math.radians(accel_rp_max_cdss / 100.0) * GRAVITY_MSS
    if _is_pos(acc):
        snap = min(snap, acc)
    return 0.5 * snap


def _t4_formula(V0, Vm, Am, Jm, tj, L):
    """calculate_path's constant-acceleration time (solutions 2 and 7): reach Vm, or use up L."""
    q = _safe_sqrt(Am ** 4 * 0.25 + Jm * Jm * V0 * V0 + Am * Am * Jm * Jm * tj * tj * 0.25
                          + Am * Jm * Jm * L * 2.0 - Am * Am * Jm * V0
                          + Am ** 3 * Jm * tj * 0.5 - Am * Jm * Jm * V0 * tj)
    base = -1.5 * Am * Am - Jm * V0 - 1.5 * Am * Jm * tj
    return _MIN(-(V0 - Vm + Am * tj + Am * Am / Jm) / Am,
                _MAX((base + q) / (Am * Jm), (base - q) / (Am * Jm)))


def calculate_path(Sm: float, Jm: float, V0: float, Am: float, Vm: float, L: float):
    """SCurve::calculate_path, line for line: (Jm, tj, t2, t4, t6) of the S-curve from speed V0 to
    at most Vm over at most ``L`` (callers pass half the leg) with snap Sm, jerk Jm, accel Am."""
    if not (_is_pos(Sm) and _is_pos(Jm) and _is_pos(Am) and _is_pos(Vm) and _is_pos(L)):
        return 0.0, 0.0, 0.0, 0.0, 0.0
    if V0 >= Vm:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    tj = Jm * math.pi / (2.0 * Sm)
    At = _MIN(_MIN(Am, (Vm - V0) / (2.0 * tj)), (L + 4.0 * V0 * tj) / (4.0 * tj * tj))
    if abs(At) < Jm * tj:
        if _is_zero(V0):
            # we do not have a solution for non-zero initial velocity
            tj = _MIN(_MIN(_MIN(tj, _powf((L * math.pi) / (8.0 * Sm), 1.0 / 4.0)),
                           _powf((Vm * math.pi) / (4.0 * Sm), 1.0 / 3.0)),
                      _safe_sqrt((Am * math.pi) / (2.0 * Sm)))
            Jm = 2.0 * Sm * tj / math.pi
            Am = Jm * tj
        else:
            # speed change: fixed tj, Jm adjusted for small changes
            Am = At
            Jm = Am / tj
        if (Vm <= V0 + 2.0 * Am * tj) or (L <= 4.0 * V0 * tj + 4.0 * Am * tj * tj):
            t2, t4, t6 = 0.0, 0.0, 0.0                       # solution 0: t6 t4 t2 = 0 0 0
        else:
            t2, t6 = 0.0, 0.0                                # solution 2: t6 t4 t2 = 0 1 0
            t4 = _MAX(_t4_formula(V0, Vm, Am, Jm, tj, L), 0.0)
    else:
        if (Vm < V0 + Am * tj + (Am * Am) / Jm) or \
                (L < 1.0 / (Jm * Jm) * (Am ** 3 + Am * Jm * (V0 * 2.0 + Am * tj * 2.0))
                 + V0 * tj * 2.0 + Am * tj * tj):
            # solution 5: t6 t4 t2 = 1 0 1; peak accel limited by the speed (quadratic) or the
            # length (cubic, Cardano)
            r = _safe_sqrt((V0 * -4.0 + Vm * 4.0 + Jm * tj * tj) / Jm)
            a_v = _MAX(Jm * (tj + r) * -0.5, Jm * (tj - r) * -0.5)
            D = (-(Jm * Jm) * L * 0.5 + Jm ** 3 * tj ** 3 * (8.0 / 27.0)
                 - Jm * tj * (Jm * Jm * tj * tj + Jm * V0 * 2.0) / 3.0 + Jm * Jm * V0 * tj)
            E = Jm * Jm * tj * tj / 9.0 - Jm * V0 * (2.0 / 3.0)
            X = _powf(_safe_sqrt(D ** 2 - E ** 3) - D, 1.0 / 3.0)
            a_l = Jm * tj * (-2.0 / 3.0) + E / X + X
            Am = _MIN(_MIN(Am, a_v), a_l)
            t2 = Am / Jm - tj
            t4 = 0.0
            t6 = t2
        else:
            t2 = Am / Jm - tj                                # solution 7: t6 t4 t2 = 1 1 1
            t4 = _MAX(_t4_formula(V0, Vm, Am, Jm, tj, L), 0.0)
            t6 = t2
    out = (Jm, tj, t2, t4, t6)
    if not all(math.isfinite(x) and not _is_neg(x) for x in out):
        return 0.0, tj, 0.0, 0.0, 0.0    # ArduPilot: INTERNAL_ERROR, Jm = t2 = t4 = t6 = 0
    return out


# --- one leg: SCurve's segment table -------------------------------------------------------------
class _Segments:
    """SCurve's segment[] array (end_time, seg_type, jerk_ref, end_accel, end_vel, end_pos)."""

    def __init__(self) -> None:
        self.rows: list[list[float]] = [[0.0, CONST, 0.0, 0.0, 0.0, 0.0]]   # SCurve::init

    def add(self, T, typ, J, A, V, P):
        self.rows.append([T, typ, J, A, V, P])

    def last(self):
        return self.rows[-1]

    def const_jerk(self, tj, J0):
        T0, _, _, A0, V0, P0 = self.last()
        if not _is_pos(tj):
            return self.add(T0, CONST, J0, A0, V0, P0)
        self.add(T0 + tj, CONST, J0, A0 + J0 * tj, V0 + A0 * tj + 0.5 * J0 * tj * tj,
                 P0 + V0 * tj + 0.5 * A0 * tj * tj + J0 * tj ** 3 / 6.0)

    @staticmethod
    def _rise(tj, Jm):
        """Acceleration, velocity and position gained over a raised-cosine jerk rise of length
        ``tj`` to ``Jm`` from rest (SCurve::add_segment_incr_jerk's AT, VT, PT)."""
        beta, alpha = math.pi / tj, Jm * 0.5
        return (alpha * tj, alpha * (tj * tj * 0.5 - 2.0 / beta ** 2),
                alpha * ((-1.0 / beta ** 2) * tj + tj ** 3 / 6.0))

    def incr_jerk(self, tj, Jm):
        T0, _, _, A0, V0, P0 = self.last()
        if not _is_pos(tj):
            return self.add(T0, CONST, 0.0, A0, V0, P0)
        AT, VT, PT = self._rise(tj, Jm)
        self.add(T0 + tj, INCR, Jm, A0 + AT, V0 + A0 * tj + VT,
                 P0 + V0 * tj + 0.5 * A0 * tj * tj + PT)

    def decr_jerk(self, tj, Jm):
        T0, _, _, A0, V0, P0 = self.last()
        if not _is_pos(tj):
            return self.add(T0, CONST, 0.0, A0, V0, P0)
        AT, VT, PT = self._rise(tj, Jm)
        beta, alpha = math.pi / tj, Jm * 0.5
        A2T, V2T = Jm * tj, Jm * tj * tj
        P2T = alpha * ((-1.0 / beta ** 2) * 2.0 * tj + (4.0 / 3.0) * tj ** 3)
        self.add(T0 + tj, DECR, Jm, (A0 - AT) + A2T, (V0 - VT) + (A0 - AT) * tj + V2T,
                 (P0 - PT) + (V0 - VT) * tj + 0.5 * (A0 - AT) * tj * tj + P2T)

    def jerk_pulse(self, tj, Jm, Tcj):
        """SCurve::add_segments_jerk."""
        self.incr_jerk(tj, Jm)
        self.const_jerk(Tcj, Jm)
        self.decr_jerk(tj, Jm)


def leg_segments(length: float, speed: float, accel: float, jerk: float,
                 snap: float | None = None) -> np.ndarray:
    """SCurve::add_segments for a rest-to-rest leg of ``length`` m: the (23, 6) segment table,
    columns end_time s, seg_type (0 const, 1 rising raised-cosine, 2 falling), jerk_ref m/s³,
    end_accel, end_vel, end_pos (along the leg). ``snap`` None → :func:`scurve_snap` (jerk)."""
    L = float(length)
    Sm = scurve_snap(jerk) if snap is None else float(snap)
    seg = _Segments()
    if _is_zero(L):
        seg.rows += [list(seg.rows[0]) for _ in range(N_SEG - 1)]
        return np.asarray(seg.rows, float)
    Jm, tj, t2, t4, t6 = calculate_path(Sm, jerk, 0.0, accel, speed, L * 0.5)
    seg.jerk_pulse(tj, Jm, t2)
    seg.const_jerk(t4, 0.0)
    seg.jerk_pulse(tj, -Jm, t6)
    seg.rows[SEG_ACCEL_END][3] = 0.0                       # remove numerical errors
    for _ in range(7):                                     # empty speed-change segments
        seg.const_jerk(0.0, 0.0)
    _, _, _, _, V14, P14 = seg.rows[SEG_SPEED_CHANGE_END]
    t15 = (L - 2.0 * P14) / V14 if V14 > 0 else math.nan
    seg.const_jerk(_MAX(0.0, t15), 0.0)
    seg.jerk_pulse(tj, -Jm, t6)
    seg.const_jerk(t4, 0.0)
    seg.jerk_pulse(tj, Jm, t2)
    seg.rows[SEG_DECEL_END][3] = 0.0
    seg.rows[SEG_DECEL_END][4] = 0.0
    tab = np.asarray(seg.rows, float)
    # SCurve::valid()
    ok = (tab.shape[0] == N_SEG and np.all(np.isfinite(tab)) and np.all(tab[:, 4] > -_FLT_EPS)
          and np.all(np.diff(tab[:, 0]) > -_FLT_EPS) and np.all(np.diff(tab[:, 5]) > -_FLT_EPS))
    require(bool(ok), "scurve.leg", dict(length=L, speed=speed, accel=accel, jerk=jerk, snap=Sm),
            "limits for which SCurve::calculate_path finds a valid path")
    return tab


def leg_phases(length: float, speed: float, accel: float, jerk: float,
               snap: float | None = None) -> np.ndarray:
    """Durations (7,) s of the leg's classical S-curve phases: jerk pulse up ``2tj + t2``,
    constant accel ``t4``, jerk pulse down ``2tj + t6``, cruise ``t15``, and the mirror image.
    Their sum is the leg time (see :func:`leg_segments`)."""
    end = leg_segments(length, speed, accel, jerk, snap)[:, 0]
    b = [0, 3, 4, 7, 15, 18, 19, 22]                      # phase boundaries (segment indices)
    return np.diff(end[b])


def _seg_eval(tab: np.ndarray, pnt, tau):
    """(P, V, A, J) of a leg at times ``tau`` within segment ``pnt`` (arrays; 0 → before the start,
    23 → after the end), SCurve::calc_javp_for_segment_*."""
    pnt = np.asarray(pnt, int)
    tau = np.asarray(tau, float)
    prev = tab[np.clip(pnt - 1, 0, N_SEG - 1)]
    inside = (pnt > 0) & (pnt < N_SEG)
    cur = tab[np.clip(pnt, 0, N_SEG - 1)]
    T0 = np.where(pnt == 0, tab[0, 0], prev[..., 0])
    A0 = np.where(pnt == 0, tab[0, 3], prev[..., 3])
    V0 = np.where(pnt == 0, tab[0, 4], prev[..., 4])
    P0 = np.where(pnt == 0, tab[0, 5], prev[..., 5])
    typ = np.where(inside, cur[..., 1], CONST)
    Jm = np.where(inside, cur[..., 2], 0.0)
    tj = np.where(inside, cur[..., 0] - prev[..., 0], 0.0)
    t = tau - T0
    # constant jerk
    Jc, Ac = Jm, A0 + Jm * t
    Vc = V0 + A0 * t + 0.5 * Jm * t * t
    Pc = P0 + V0 * t + 0.5 * A0 * t * t + Jm * t ** 3 / 6.0
    # raised cosine (incr: phase t, decr: phase t + tj, with the decr offsets AT, VT, PT)
    ok = tj >= _FLT_EPS
    tjs = np.where(ok, tj, 1.0)
    alpha, beta = Jm * 0.5, math.pi / tjs
    AT = alpha * tjs
    VT = alpha * (tjs * tjs * 0.5 - 2.0 / beta ** 2)
    PT = alpha * ((-1.0 / beta ** 2) * tjs + tjs ** 3 / 6.0)
    Ji = alpha * (1.0 - np.cos(beta * t))
    Ai = A0 + alpha * t - (alpha / beta) * np.sin(beta * t)
    Vi = (V0 + A0 * t + alpha * 0.5 * t * t + (alpha / beta ** 2) * np.cos(beta * t)
          - alpha / beta ** 2)
    Pi = (P0 + V0 * t + 0.5 * A0 * t * t + (-alpha / beta ** 2) * t + alpha * t ** 3 / 6.0
          + (alpha / beta ** 3) * np.sin(beta * t))
    u = t + tjs
    Jd = alpha * (1.0 - np.cos(beta * u))
    Ad = (A0 - AT) + alpha * u - (alpha / beta) * np.sin(beta * u)
    Vd = ((V0 - VT) + (A0 - AT) * t + 0.5 * alpha * u * u + (alpha / beta ** 2) * np.cos(beta * u)
          - alpha / beta ** 2)
    Pd = ((P0 - PT) + (V0 - VT) * t + 0.5 * (A0 - AT) * t * t + (-alpha / beta ** 2) * u
          + (alpha / 6.0) * u ** 3 + (alpha / beta ** 3) * np.sin(beta * u))
    out = []
    for c, i, d, hold in ((Pc, Pi, Pd, P0), (Vc, Vi, Vd, V0), (Ac, Ai, Ad, A0), (Jc, Ji, Jd, 0.0)):
        x = np.where(typ == INCR, i, np.where(typ == DECR, d, c))
        out.append(np.where((typ != CONST) & ~ok, hold, x))
    return tuple(out)


def _find_seg(tab, tau):
    """SCurve::get_jerk_accel_vel_pos_at_time's segment search: the first segment whose end time
    exceeds ``tau`` (0 before the start, 23 after the end)."""
    ends = tab[:, 0]
    return np.where(np.asarray(tau) < ends[0], 0, np.searchsorted(ends, tau, side="right"))


def leg_eval(tab: np.ndarray, tau):
    """(P, V, A, J) along the leg at leg times ``tau`` (s, array), as SCurve evaluates them."""
    P, V, A, J = _seg_eval(tab, _find_seg(tab, tau), tau)
    return np.maximum(P, 0.0), V, A, J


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


@dataclass(frozen=True)
class Leg:
    start: np.ndarray      # (3,) m
    delta: np.ndarray      # (3,) m
    seg: np.ndarray        # (23, 6) SCurve segment table
    speed: float           # planned speed limit along the leg (vel_max), m/s
    t0: float = 0.0        # start time, s

    @property
    def duration(self) -> float:
        return float(self.seg[SEG_DECEL_END, 0])

    @property
    def accel_end(self) -> float:
        """SCurve::time_accel_end."""
        return float(self.seg[SEG_ACCEL_END, 0])

    @property
    def decel_start(self) -> float:
        """SCurve::time_decel_start."""
        return float(self.seg[SEG_CONST, 0])

    @property
    def unit(self) -> np.ndarray:
        return self.delta / np.linalg.norm(self.delta)

    def rel(self, tau):
        """World-frame displacement, velocity, acceleration, jerk (…, 3) at leg time ``tau``
        (held at rest outside [0, duration])."""
        tau = np.clip(np.asarray(tau, float), 0.0, self.duration)
        return tuple(np.multiply.outer(x, self.unit) for x in leg_eval(self.seg, tau))


def _check_pos(name, v):
    require(finite_number(v) and v > 0,
            f"scurve.{name}", v, "a finite number > 0")


def plan_legs(start, waypoints, speed: float, accel: float, jerk: float = WPNAV_JERK_M_S3,
              corner: str = "blend", radius: float = WPNAV_RADIUS_M,
              accel_corner: float = 0.0, speed_up: float | None = None,
              speed_down: float | None = None, accel_z: float | None = None,
              start_hold_s: float = 0.0, end_hold_s: float = 0.0, check_dt: float = 0.0025,
              snap: float | None = None) -> tuple[list[Leg], float]:
    """Plan ``start`` → each waypoint (m, z up) with the S-curve (:mod:`sims.scurve`): the timed
    legs and the end time (s, the last leg's end plus ``end_hold_s``).

    ``speed``/``accel`` are the horizontal limits (WPNAV_SPEED, WPNAV_ACCEL in SI); vertical
    limits ``speed_up``/``speed_down``/``accel_z`` default to the horizontal ones and combine by
    :func:`kinematic_limit`. ``accel_corner`` ≤ 0 means 2·``accel`` (WPNAV_ACCEL_C = 0).
    ``check_dt`` is the tick (s) at which the corner start condition is checked (400 Hz).
    ``jerk`` is the S-curve jerk (m/s³), ``snap`` (m/s⁴) None → :func:`scurve_snap` (jerk) with
    the ArduCopter defaults ATC_INPUT_TC 0.15 s, ATC_ACCEL_R/P_MAX 110000 cdeg/s².
    """
    for k, v in (("speed", speed), ("accel", accel), ("jerk", jerk), ("check_dt", check_dt)):
        _check_pos(k, v)
    sm = scurve_snap(jerk) if snap is None else snap
    _check_pos("snap", sm)
    require(corner in ("blend", "stop"), "scurve.corner", corner, '"blend" or "stop"')
    require(finite_number(radius) and radius >= 0,
            "scurve.radius", radius, "a finite number >= 0 (m)")
    for k, v in (("start_hold_s", start_hold_s), ("end_hold_s", end_hold_s)):
        require(finite_number(v) and v >= 0, f"scurve.{k}", v,
                "a finite number >= 0 (s)")
    su = speed if speed_up is None else speed_up
    sd = speed if speed_down is None else speed_down
    az = accel if accel_z is None else accel_z
    for k, v in (("speed_up", su), ("speed_down", sd), ("accel_z", az)):
        _check_pos(k, v)
    ac = accel_corner if accel_corner > 0 else 2.0 * accel
    pos = np.asarray(start, float)
    require(bool(pos.shape == (3,) and np.all(np.isfinite(pos))), "scurve.start", start,
            "3 finite numbers (m)")
    legs: list[Leg] = []
    for i, w in enumerate(waypoints):
        w = np.asarray(w, float)
        require(bool(w.shape == (3,) and np.all(np.isfinite(w))), f"scurve.waypoints[{i}]", w,
                "3 finite numbers (m)")
        d = w - pos
        L = float(np.linalg.norm(d))
        if L > 0.0:
            vm = kinematic_limit(d, speed, su, sd)
            am = kinematic_limit(d, accel, az, az)
            legs.append(Leg(pos.copy(), d, leg_segments(L, vm, am, jerk, sm), vm))
        pos = w
    require(len(legs) > 0 or start_hold_s + end_hold_s > 0, "scurve.waypoints", list(waypoints),
            "at least one waypoint away from the start, or a hold")
    t = float(start_hold_s)
    timed: list[Leg] = []
    for i, lg in enumerate(legs):
        if i > 0 and corner == "blend":
            t = _blend_start(timed[-1], lg, radius, ac, az, check_dt)
        lg = Leg(lg.start, lg.delta, lg.seg, lg.speed, t)
        timed.append(lg)
        t = lg.t0 + lg.duration
    end = (timed[-1].t0 + timed[-1].duration if timed else start_hold_s) + end_hold_s
    return timed, end


def _blend_start(prev: Leg, nxt: Leg, radius, accel_corner, accel_z, check_dt) -> float:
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


def knot_table(start, legs: list[Leg], end: float) -> tuple:
    """Sum of the legs as one table of knot states and per-interval jerk terms (exact), NumPy:
    (t0, pos, vel, acc, jerk, cos_c, sin_c, beta, arrival), the fields of
    :class:`sims.scurve.SCurveTrajectory` (its ``yaw`` and ``end`` aside)."""
    knots = {0.0, float(end)}
    for lg in legs:
        knots.update((lg.t0 + lg.seg[:, 0]).tolist())
    tk = np.array(sorted(knots))
    tk = tk[np.concatenate([[True], np.diff(tk) > 1e-12])]
    n = tk.size
    mid = np.append((tk[:-1] + tk[1:]) / 2, tk[-1] + 1.0)
    P = np.tile(start, (n, 1))
    V, A, J = (np.zeros((n, 3)) for _ in range(3))
    terms: list[list[tuple[float, np.ndarray, np.ndarray]]] = [[] for _ in range(n)]
    for lg in legs:
        u = lg.unit
        pnt = _find_seg(lg.seg, mid - lg.t0)         # the leg's segment on each interval
        tau = tk - lg.t0
        s, v, a, j = _seg_eval(lg.seg, pnt, tau)     # state at the knot, within that segment
        P += np.multiply.outer(s, u)
        V += np.multiply.outer(v, u)
        A += np.multiply.outer(a, u)
        inside = (pnt > 0) & (pnt < N_SEG)
        for k in np.flatnonzero(inside):
            _, typ, Jm, *_ = lg.seg[pnt[k]]
            tj = lg.seg[pnt[k], 0] - lg.seg[pnt[k] - 1, 0]
            if typ == CONST or tj < _FLT_EPS:
                J[k] += Jm * u
                continue
            alpha, beta = Jm / 2, math.pi / tj
            phase = beta * (tau[k] - lg.seg[pnt[k] - 1, 0] + (tj if typ == DECR else 0.0))
            J[k] += alpha * u
            terms[k].append((beta, -alpha * math.cos(phase) * u, alpha * math.sin(phase) * u))
    K = max(1, max(len(x) for x in terms))
    B = np.ones((n, K))
    Cc, Sc = np.zeros((n, K, 3)), np.zeros((n, K, 3))
    for i, lst in enumerate(terms):
        for m, (b, c, s_) in enumerate(lst):
            B[i, m], Cc[i, m], Sc[i, m] = b, c, s_
    arrival = np.array([lg.t0 + lg.duration for lg in legs])
    return tk, P, V, A, J, Cc, Sc, B, arrival


def square_waypoints(side_m: float = 20.0, z_m: float = 5.0):
    """The [RECON] square: corners and side midpoints (8 waypoints), counter-clockwise from (0,0)."""
    h = side_m / 2
    pts = [(h, 0), (side_m, 0), (side_m, h), (side_m, side_m), (h, side_m), (0, side_m), (0, h),
           (0, 0)]
    return [(x, y, z_m) for x, y in pts]


def square_plan(settings, jerk: float = WPNAV_JERK_M_S3, radius: float = WPNAV_RADIUS_M,
                corner: str = "blend", snap: float | None = None) -> tuple[list[Leg], float]:
    """:func:`plan_legs` of the ``square`` scenario (``settings``: its settings or their dict)."""
    s = settings
    return plan_legs((0.0, 0.0, s["z_m"]), square_waypoints(s["side_m"], s["z_m"]), s["speed_m_s"],
                     s["accel_m_s2"], jerk, corner=corner, radius=radius, start_hold_s=s["start_hold_s"],
                     end_hold_s=s["end_hold_s"], snap=snap)


__all__ = ["ATC_ACCEL_RP_MAX_CDSS", "ATC_INPUT_TC_S", "CONST", "DECR", "GRAVITY_MSS", "INCR", "N_SEG",
           "SEG_ACCEL_END", "SEG_CONST", "SEG_DECEL_END", "SEG_INIT", "SEG_SPEED_CHANGE_END", "WPNAV_JERK_M_S3",
           "WPNAV_RADIUS_M", "Leg", "calculate_path", "kinematic_limit", "knot_table", "leg_eval", "leg_phases",
           "leg_segments", "plan_legs", "scurve_snap", "square_plan", "square_waypoints"]
