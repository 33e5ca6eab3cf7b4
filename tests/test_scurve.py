"""S-curve planner (ArduPilot SCurve, raised-cosine jerk): kinematics against numerical
integration, leg times, limits, continuity, derivatives, arrival, corner blending."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.integrate import cumulative_simpson
from scipy.optimize import brentq

from qftjax.errors import QFTInputError
from sims.controllers.base import Reference
from sims.scurve import leg_eval, leg_phases, leg_segments, plan_waypoints, square_scurve_reference
from sims.scurve_plan import _seg_eval

_EVAL = jax.jit(jax.vmap(lambda tr, t: tr.state_at(t), in_axes=(None, 0)))
_PAD = 128


def _padded(tr):
    """The same trajectory with its table padded to _PAD knots (rest after the end), so one
    compilation serves every hypothesis example."""
    n = tr.t0.shape[0]
    assert n <= _PAD
    extra = tr.end + 1.0 + jnp.arange(_PAD - n, dtype=tr.t0.dtype)
    rep = lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], _PAD - n, axis=0)])  # noqa: E731
    return dataclasses.replace(tr, t0=jnp.concatenate([tr.t0, extra]), pos=rep(tr.pos),
                               vel=rep(tr.vel), acc=rep(tr.acc), jerk=rep(tr.jerk),
                               cos_c=rep(tr.cos_c), sin_c=rep(tr.sin_c), beta=rep(tr.beta))


def _dense(tr, n=40001):
    t = np.linspace(-0.5, tr.duration + 0.5, n)
    p, v, a, j = (np.asarray(x) for x in _EVAL(_padded(tr), jnp.asarray(t)))
    return t, p, v, a, j


def _norm(x):
    return np.linalg.norm(x, axis=1)


SNAP = 0.5 * 1.0 * math.pi / (2 * 0.15)   # AC_WPNav snap for J = 1 m/s³, ATC_INPUT_TC 0.15 s


def _snap(j):
    """AC_WPNav::calc_scurve_jerk_and_snap with the ArduCopter defaults (ATC_INPUT_TC 0.15 s;
    ATC_ACCEL_R/P_MAX 1100 deg/s² · g ≈ 188 m/s⁴ never binds for the jerks used here)."""
    return 0.5 * min(j * math.pi / (2 * 0.15), math.radians(1100.0) * 9.80665)


def _reference_leg(L, v, a, j, S):
    """Independent rest-to-rest raised-cosine S-curve: SCurve's profile family (jerk pulses of
    rise/fall time tj = π·j/(2·S) around a hold of j for t2, constant accel for t4) with the
    fastest peak speed that fits, found by root finding on the accel-phase distance (not by
    calculate_path's closed forms). Valid where the firmware keeps tj (a, v/(2tj), L/(8tj²) all
    ≥ j·tj). Returns dict(tj, t2, t4, tc, vp, ap, T)."""
    tj = math.pi * j / (2 * S)

    def shape(vp):            # peak accel, t2, t4, accel-phase time for reaching vp from rest
        ap = min(a, j * (-tj + math.sqrt(tj * tj + 4 * vp / j)) / 2)
        t4 = max(0.0, (vp - ap * (tj + ap / j)) / ap)
        return ap, ap / j - tj, t4, 4 * tj + 2 * (ap / j - tj) + t4

    dist = lambda vp: vp * shape(vp)[3] / 2  # noqa: E731  (the accel phase is point-symmetric)
    vp = v if dist(v) <= L / 2 else brentq(lambda x: dist(x) - L / 2, 2 * j * tj * tj, v,
                                           xtol=1e-15, rtol=1e-15)
    ap, t2, t4, Ta = shape(vp)
    tc = max(0.0, (L - 2 * dist(vp)) / vp)
    return dict(tj=tj, t2=t2, t4=t4, tc=tc, vp=vp, ap=ap, T=2 * Ta + tc)


def _generic(L, v, a, j, S, margin=1.01):
    """True where the firmware keeps tj = π·j/(2·S) (calculate_path's second branch)."""
    tj = math.pi * j / (2 * S)
    return min(a, v / (2 * tj), L / 2 / (4 * tj * tj)) >= margin * j * tj


def _reference_jerk(t, r, j):
    """SCurve's jerk along a rest-to-rest leg, written from its segment definitions: raised
    cosine up j/2·(1 − cos(πτ/tj)), hold, raised cosine down j/2·(1 + cos(πτ/tj))."""
    tj, t2, t4, tc = r["tj"], r["t2"], r["t4"], r["tc"]

    def pulse(tau, sign):             # one add_segments_jerk(tj, sign·j, t2), zero outside
        up = (tau >= 0) & (tau < tj)
        hold = (tau >= tj) & (tau < tj + t2)
        down = (tau >= tj + t2) & (tau < 2 * tj + t2)
        return sign * j * np.where(up, 0.5 * (1 - np.cos(np.pi * tau / tj)),
                                   np.where(hold, 1.0, np.where(
                                       down, 0.5 * (1 + np.cos(np.pi * (tau - tj - t2) / tj)),
                                       0.0)))
    P = 2 * tj + t2                   # one pulse
    Ta = 2 * P + t4                   # the accel S-curve
    return (pulse(t, 1) + pulse(t - P - t4, -1)
            + pulse(t - Ta - tc, -1) + pulse(t - Ta - tc - P - t4, 1))


leg = st.tuples(st.floats(0.01, 50.0), st.floats(0.2, 5.0), st.floats(0.2, 5.0),
                st.floats(0.2, 5.0), st.floats(0.5, 40.0))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(leg)
def test_leg_time_matches_reference(args):
    """(b) The leg time: SCurve's 23 segments sum to 2·(4tj + t2 + t4 + t6) + t15, equal to the
    independent root-finding reference (rel 1e-9) wherever the firmware keeps tj."""
    L, v, a, j, S = args
    assume(_generic(L, v, a, j, S))
    seg = leg_segments(L, v, a, j, S)
    ph = leg_phases(L, v, a, j, S)
    r = _reference_leg(L, v, a, j, S)
    assert np.sum(ph) == pytest.approx(r["T"], rel=1e-9)
    assert seg[22, 0] == pytest.approx(np.sum(ph), rel=1e-12)
    assert ph[0] == pytest.approx(2 * r["tj"] + r["t2"], rel=1e-9)
    assert ph[1] == pytest.approx(r["t4"], abs=1e-9 * r["T"])
    assert seg[22, 5] == pytest.approx(L, rel=1e-12)       # ends at the waypoint
    if r["vp"] == v:   # speed reached: leg time = L/v + the accel S-curve's time
        assert np.sum(ph) == pytest.approx(L / v + 4 * r["tj"] + 2 * r["t2"] + r["t4"], rel=1e-9)


def test_very_short_leg_shortens_tj():
    """calculate_path's first branch: half the leg shorter than 4·j·tj³ → tj' = (L·π/(16·Sm))^¼,
    pure raised-cosine pulses, jerk 2·Sm·tj'/π < j, leg time 8·tj'."""
    L, v, a, j, S = 0.05, 1.5, 2.5, 1.0, SNAP
    tjp = (L * math.pi / (16 * S)) ** 0.25
    ph = leg_phases(L, v, a, j, S)
    seg = leg_segments(L, v, a, j, S)
    assert np.sum(ph) == pytest.approx(8 * tjp, rel=1e-6)
    assert np.abs(seg[:, 2]).max() == pytest.approx(2 * S * tjp / math.pi, rel=1e-9)
    assert seg[22, 5] == pytest.approx(L, rel=1e-9)
    tr = plan_waypoints((0, 0, 0), [(L, 0, 0)], v, a, j, corner="stop", dtype=jnp.float64,
                        snap=S)
    _check_limits_and_calculus(tr, v, a, j)


@pytest.mark.parametrize("L,v,a,j,kind", [
    (10.0, 1.5, 2.5, 1.0, "speed, jerk-limited accel"),    # the square's legs
    (100.0, 5.0, 1.0, 2.0, "speed and accel reached"),
    (0.5, 5.0, 1.0, 2.0, "neither speed nor accel"),
    (3.0, 5.0, 1.0, 2.0, "accel reached, speed not"),
])
def test_leg_kinematics_vs_numerical_integration(L, v, a, j, kind):
    """(a) A straight leg's p, v, a, j (the JAX table and SCurve's per-segment closed forms)
    against the raised-cosine jerk integrated numerically (cumulative Simpson, 400k samples:
    its error ≤ 5e-10 m here; tolerances 1e-8 m, 1e-10 m/s, 1e-10 m/s², 1e-12 m/s³), plus the
    profile kind: which limits are reached, peak speed and acceleration."""
    S = _snap(j)
    assert _generic(L, v, a, j, S)
    r = _reference_leg(L, v, a, j, S)
    t = np.linspace(0.0, r["T"], 400001)
    jr = _reference_jerk(t, r, j)
    ar = cumulative_simpson(jr, x=t, initial=0.0)
    vr = cumulative_simpson(ar, x=t, initial=0.0)
    pr = cumulative_simpson(vr, x=t, initial=0.0)
    assert pr[-1] == pytest.approx(L, abs=1e-8) and abs(vr[-1]) < 1e-10   # the reference itself
    tr = plan_waypoints((0, 0, 0), [(L, 0, 0)], v, a, j, corner="stop", dtype=jnp.float64)
    assert tr.duration == pytest.approx(r["T"], rel=1e-9)
    ts = t[::40]
    pt, vt, at, jt = (np.asarray(x)[:, 0] for x in _EVAL(_padded(tr), jnp.asarray(ts)))
    seg = leg_segments(L, v, a, j)
    pe, ve, ae, je = leg_eval(seg, ts)
    for got in ((pt, vt, at, jt), (pe, ve, ae, je)):
        for x, ref, tol in zip(got, (pr[::40], vr[::40], ar[::40], jr[::40]),
                               (1e-8, 1e-10, 1e-10, 1e-12)):
            assert np.abs(x - ref).max() < tol
    ph = leg_phases(L, v, a, j)
    vmax, amax, jmax = np.abs(vt).max(), np.abs(at).max(), np.abs(jt).max()
    assert vmax == pytest.approx(r["vp"], rel=1e-9) and amax == pytest.approx(r["ap"], rel=1e-7)
    assert jmax == pytest.approx(j, rel=1e-6)
    if "neither" in kind:
        assert ph[1] == 0 and ph[3] == 0 and vmax < v and amax < a
    if "accel reached" in kind:
        assert ph[1] > 0 and amax == pytest.approx(a, rel=1e-9)
    if "speed, " in kind or "speed and" in kind:
        assert ph[3] > 0 and vmax == pytest.approx(v, rel=1e-9)
    if "jerk-limited" in kind:   # peak accel j·(tj + t2) from ap·(tj + ap/j) = v
        tj = math.pi * j / (2 * S)
        assert ph[1] == 0 and amax == pytest.approx(j * (-tj + math.sqrt(tj ** 2 + 4 * v / j)) / 2,
                                                    rel=1e-7)
    if "speed not" in kind:
        assert ph[3] == 0 and vmax < v


def test_segment_boundaries_continuous():
    """(d) p, v, a (and, the profile being raised-cosine, j) continuous across every segment
    boundary: SCurve's stored segment end states equal its in-segment formulas at the segment
    end, and the JAX table has no jump at any knot (single leg and the blended square)."""
    for L, v, a, j in ((10.0, 1.5, 2.5, 1.0), (100.0, 5.0, 1.0, 2.0), (3.0, 5.0, 1.0, 2.0),
                       (0.05, 1.5, 2.5, 1.0)):
        seg = leg_segments(L, v, a, j)
        for i in range(1, 23):
            P, V, A, J = _seg_eval(seg, i, seg[i, 0])
            assert abs(P - seg[i, 5]) < 1e-12 and abs(V - seg[i, 4]) < 1e-12
            assert abs(A - seg[i, 3]) < 1e-12
    s = dict(side_m=20.0, z_m=5.0, speed_m_s=1.5, accel_m_s2=2.5, start_hold_s=3.0,
             end_hold_s=3.0)
    for tr in (plan_waypoints((0, 0, 0), [(10.0, 0, 0)], 1.5, 2.5, 1.0, corner="stop",
                              dtype=jnp.float64),
               square_scurve_reference(s, dtype=jnp.float64)):
        tk = np.asarray(tr.t0)
        eps = 1e-9
        lo = [np.asarray(x) for x in _EVAL(_padded(tr), jnp.asarray(tk - eps))]
        hi = [np.asarray(x) for x in _EVAL(_padded(tr), jnp.asarray(tk + eps))]
        for x, y, tol in zip(lo, hi, (1e-8, 1e-8, 1e-8, 1e-7)):
            assert np.abs(x - y).max() < tol


def _check_limits_and_calculus(tr, v, a, j, vmul=1.0, amul=1.0, jmul=1.0):
    """(c) |v| ≤ speed, |a| ≤ accel, |j| ≤ jerk (times the superposition factors), the jerk
    continuous with |snap| ≤ the snap limit, and v, a the derivatives of p, v."""
    t, p, vel, acc, jerk = _dense(tr)
    dt = t[1] - t[0]
    tol = 1 + 1e-9
    # raised-cosine jerk: continuous, rate ≤ Sm (peak of Jm/2·π/tj·sin = Sm)
    assert np.abs(np.diff(jerk, axis=0)).max() <= _snap(j) * jmul * dt * tol + 1e-12
    # ArduPilot's kinematic_limit: horizontal and vertical parts limited separately
    for x, lim in ((vel, v * vmul), (acc, a * amul)):
        assert _norm(x[:, :2]).max() <= lim * tol and np.abs(x[:, 2]).max() <= lim * tol
    assert _norm(jerk).max() <= j * jmul * tol
    # acceleration continuous: no jump beyond jerk·dt
    assert np.abs(np.diff(acc, axis=0)).max() <= j * jmul * dt * tol + 1e-12
    # velocity = dp/dt, acceleration = dv/dt (central differences; error O(j dt²))
    dp = (p[2:] - p[:-2]) / (2 * dt)
    dv = (vel[2:] - vel[:-2]) / (2 * dt)
    assert np.abs(dp - vel[1:-1]).max() <= j * jmul * dt ** 2 + 1e-9
    assert np.abs(dv - acc[1:-1]).max() <= j * jmul * dt + 1e-9


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-5, 5)),
                min_size=1, max_size=4), st.floats(0.3, 4.0), st.floats(0.3, 4.0),
       st.floats(0.3, 4.0))
def test_stop_mode_limits_arrival(points, v, a, j):
    assume(any(np.linalg.norm(pt) > 1e-6 for pt in points))
    tr = plan_waypoints((0, 0, 0), points, v, a, j, corner="stop", dtype=jnp.float64)
    _check_limits_and_calculus(tr, v, a, j)
    # arrival at each (distinct) waypoint, at rest, at the planned arrival time
    legs_end = [np.asarray(pt, float) for i, pt in enumerate(points)
                if np.linalg.norm(np.asarray(pt) - (np.asarray(points[i - 1]) if i else 0)) > 0]
    arr = np.asarray(tr.arrival)
    assert len(arr) == len(legs_end)
    at = _EVAL(_padded(tr), jnp.asarray(arr))
    for k, pt in enumerate(legs_end):
        p, vel, acc = (np.asarray(x[k]) for x in at[:3])
        assert np.abs(p - pt).max() < 1e-9
        assert np.abs(vel).max() < 1e-9 and np.abs(acc).max() < 1e-9


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=2, max_size=4),
       st.floats(0.3, 4.0), st.floats(0.3, 4.0), st.floats(0.3, 4.0), st.floats(0.0, 3.0))
def test_blend_mode_limits(points, v, a, j, radius):
    """Superposed legs: speed within the limit; accel and jerk within twice (triangle inequality);
    the final waypoint reached at rest; the path stays within ``radius`` of every corner."""
    pts = [(x, y, 2.0) for x, y in points]
    assume(any(math.hypot(x, y) > 1e-6 for x, y in points))
    tr = plan_waypoints((0, 0, 2.0), pts, v, a, j, corner="blend", radius=radius,
                        dtype=jnp.float64)
    _check_limits_and_calculus(tr, v, a, j, amul=2.0, jmul=2.0)
    t, pd, vd, *_ = _dense(tr)
    end = np.searchsorted(t, tr.duration)   # samples at and after the end: at rest at the goal
    assert np.abs(pd[end:] - pts[-1]).max() < 1e-9 and np.abs(vd[end:]).max() < 1e-9
    gap = v * (t[1] - t[0])            # sampling resolution of the path
    for c in pts[:-1]:
        assert np.linalg.norm(pd - np.asarray(c), axis=1).min() <= radius + gap


def test_square_blend_properties():
    """The default square (1.5 m/s, 2.5 m/s², WPNAV_JERK 1 m/s³, snap 5.236 m/s⁴ → tj 0.3 s):
    collinear midpoints blend to constant speed, 90° corners peak at √2 × the leg's jerk-limited
    peak accel J·(tj + t2) = J·(−tj + √(tj² + 4v/J))/2 = 1.0839 m/s² (raised cosine; the
    constant-jerk profile had √(v·J) = 1.2247)."""
    s = dict(side_m=20.0, z_m=5.0, speed_m_s=1.5, accel_m_s2=2.5, start_hold_s=3.0,
             end_hold_s=3.0)
    tr = square_scurve_reference(s, dtype=jnp.float64)
    t, p, vel, acc, jerk = _dense(tr, 120001)
    tj = 0.3
    ap = (-tj + math.sqrt(tj * tj + 4 * 1.5 / 1.0)) / 2
    assert _norm(acc).max() == pytest.approx(math.sqrt(2) * ap, rel=1e-6)
    assert _norm(vel).max() == pytest.approx(1.5, rel=1e-9)
    # through the first midpoint (10, 0): speed stays 1.5 while passing
    near = np.abs(p[:, 0] - 10.0) < 1.0
    assert np.allclose(_norm(vel[near & (p[:, 1] < 1e-6)]), 1.5, rtol=1e-9)
    # blend: each 10 m leg starts the instant the previous one starts braking (remaining time =
    # the next leg's accel S-curve, the mid-turn tests pass), i.e. every L/v; stop: at arrival
    T = float(np.sum(leg_phases(10.0, 1.5, 2.5, 1.0)))
    starts = np.asarray(tr.arrival) - T
    assert np.allclose(np.diff(starts), 10.0 / 1.5, rtol=0, atol=1e-9) and starts[0] == 3.0
    assert np.asarray(tr.beta).shape[1] == 2                  # at most two legs superposed
    corner = np.linalg.norm(p[:, :2] - (20.0, 0.0), axis=1).min()
    assert 0.4 < corner < 0.5                                  # cuts the corner by 0.445 m < 2 m
    ts = square_scurve_reference(s, corner="stop", dtype=jnp.float64)
    arr = np.asarray(ts.arrival)
    assert np.allclose(np.diff(arr), T, rtol=0, atol=1e-9) and arr[0] == pytest.approx(3.0 + T)
    r = tr.at(12.0)
    assert isinstance(r, Reference) and r.pos.shape == (3,) and not bool(r.use_attitude_ref)


def test_jit_scan_float32():
    s = dict(side_m=20.0, z_m=5.0, speed_m_s=1.5, accel_m_s2=2.5, start_hold_s=3.0,
             end_hold_s=3.0)
    tr32 = square_scurve_reference(s)
    tr64 = square_scurve_reference(s, dtype=jnp.float64)

    def body(c, t):
        return c, tr32.at(t).pos
    ts = jnp.arange(0, 60.0, 0.01, dtype=jnp.float32)
    _, ps = jax.lax.scan(body, 0.0, ts)
    ref = np.asarray(jax.vmap(lambda t: tr64.state_at(t)[0])(ts.astype(jnp.float64)))
    assert ps.dtype == jnp.float32
    assert np.abs(np.asarray(ps) - ref).max() < 1e-4


def test_validation():
    with pytest.raises(QFTInputError, match="scurve.jerk"):
        plan_waypoints((0, 0, 0), [(1, 0, 0)], 1.0, 1.0, 0.0)
    with pytest.raises(QFTInputError, match="scurve.corner"):
        plan_waypoints((0, 0, 0), [(1, 0, 0)], 1.0, 1.0, 1.0, corner="round")
    with pytest.raises(QFTInputError, match=r"scurve.waypoints\[1\]"):
        plan_waypoints((0, 0, 0), [(1, 0, 0), (1, 2)], 1.0, 1.0, 1.0)
    with pytest.raises(QFTInputError, match="scurve.waypoints"):
        plan_waypoints((0, 0, 0), [(0, 0, 0)], 1.0, 1.0, 1.0)
