"""S-curve planner: limits, continuity, derivatives, arrival, closed-form durations."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from qftjax.errors import QFTInputError
from sims.controllers.base import Reference
from sims.scurve import leg_phases, plan_waypoints, square_scurve_reference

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
                               vel=rep(tr.vel), acc=rep(tr.acc), jerk=rep(tr.jerk))


def _dense(tr, n=40001):
    t = np.linspace(-0.5, tr.duration + 0.5, n)
    p, v, a, j = (np.asarray(x) for x in _EVAL(_padded(tr), jnp.asarray(t)))
    return t, p, v, a, j


def _norm(x):
    return np.linalg.norm(x, axis=1)


def _duration_reference(L, v, a, j):
    """Independent duration: the peak speed by root finding on the rest-to-rest distance."""
    def t_acc(vp):   # rest → vp, jerk-limited then accel-limited
        return 2 * math.sqrt(vp / j) if vp <= a * a / j else vp / a + a / j
    dist = lambda vp: vp * t_acc(vp)  # noqa: E731  (accel + brake distance, symmetric)
    if dist(v) <= L:
        return 2 * t_acc(v) + (L - dist(v)) / v
    vp = brentq(lambda x: dist(x) - L, 1e-12, v, xtol=1e-15, rtol=1e-15)
    return 2 * t_acc(vp)


leg = st.tuples(st.floats(0.01, 50.0), st.floats(0.2, 5.0), st.floats(0.2, 5.0),
                st.floats(0.2, 5.0))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(leg)
def test_leg_duration_matches_closed_form(args):
    L, v, a, j = args
    assert np.sum(leg_phases(L, v, a, j)) == pytest.approx(_duration_reference(L, v, a, j),
                                                           rel=1e-9)


@pytest.mark.parametrize("L,v,a,j,kind", [
    (20.0, 1.5, 2.5, 1.0, "speed, jerk-limited accel"),    # the square's legs
    (100.0, 5.0, 1.0, 2.0, "speed and accel reached"),
    (0.5, 5.0, 1.0, 2.0, "neither speed nor accel"),
    (3.0, 5.0, 1.0, 2.0, "accel reached, speed not"),
])
def test_degenerate_legs_closed_form(L, v, a, j, kind):
    ph = leg_phases(L, v, a, j)
    tr = plan_waypoints((0, 0, 0), [(L, 0, 0)], v, a, j, corner="stop", dtype=jnp.float64)
    assert tr.duration == pytest.approx(_duration_reference(L, v, a, j), rel=1e-12)
    t, p, vel, acc, jerk = _dense(tr)
    vmax, amax = _norm(vel).max(), _norm(acc).max()
    if "neither" in kind:
        assert ph[1] == 0 and ph[3] == 0 and vmax < v and amax < a
        assert vmax == pytest.approx((L * math.sqrt(j) / 2) ** (2 / 3), rel=1e-9)
    if "accel reached" in kind:
        assert ph[1] > 0 and amax == pytest.approx(a, rel=1e-9)
    if "speed, " in kind or "speed and" in kind:
        assert ph[3] > 0 and vmax == pytest.approx(v, rel=1e-9)
    if "speed not" in kind:
        assert ph[3] == 0 and vmax < v


def _check_limits_and_calculus(tr, v, a, j, vmul=1.0, amul=1.0, jmul=1.0):
    t, p, vel, acc, jerk = _dense(tr)
    dt = t[1] - t[0]
    tol = 1 + 1e-9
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
    """The default square (1.5 m/s, 2.5 m/s², WPNAV_JERK 1 m/s³): collinear midpoints blend to
    constant speed, 90° corners peak at √2 × the leg's jerk-limited accel √(v·J)."""
    s = dict(side_m=20.0, z_m=5.0, speed_m_s=1.5, accel_m_s2=2.5, start_hold_s=3.0,
             end_hold_s=3.0)
    tr = square_scurve_reference(s, dtype=jnp.float64)
    t, p, vel, acc, jerk = _dense(tr, 120001)
    ap = math.sqrt(1.5 * 1.0)
    assert _norm(acc).max() == pytest.approx(math.sqrt(2) * ap, rel=1e-6)
    assert _norm(vel).max() == pytest.approx(1.5, rel=1e-9)
    # through the first midpoint (10, 0): speed stays 1.5 while passing
    near = np.abs(p[:, 0] - 10.0) < 1.0
    assert np.allclose(_norm(vel[near & (p[:, 1] < 1e-6)]), 1.5, rtol=1e-9)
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
