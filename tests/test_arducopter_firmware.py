"""ArduCopter baseline against the firmware's structure (ArduPilot master, 2025): the rate loop
runs on the previous tick's rate target, the FF-disabled attitude target, AC_PID_Basic for
PSC_VELZ, AC_PID_2D::update_i and limit_accel_xy, the althold lean limit. Each against a
hand-derived reference of the firmware's equations (plain floats) or scipy."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.controllers import arducopter as ac
from sims.controllers.ac_pid import (PID2DGains, PIDBasicGains, pid2d_init, pid2d_step,
                                     pid2d_update_i, pid_basic_init, pid_basic_step)
from sims.controllers.base import AttitudeSetpoint, Observation, Reference
from sims.controllers.discrete import limit_accel_xy

DT = 1.0 / 400.0
G = 9.80665


def _alpha(fc, dt=DT):
    return 1.0 if fc <= 0 else dt / (dt + 1.0 / (2 * math.pi * fc))


def _ref_sqrt(error, p, lim, dt):
    """AP_Math sqrt_controller (plain floats)."""
    if lim <= 0:
        rate = error * p
    else:
        ld = lim / p ** 2
        if error > ld:
            rate = math.sqrt(2 * lim * (error - ld / 2))
        elif error < -ld:
            rate = -math.sqrt(2 * lim * (-error - ld / 2))
        else:
            rate = error * p
    if dt > 0:
        rate = min(max(rate, -abs(error) / dt), abs(error) / dt)
    return rate


def _ref_ac_pid(kp, ki, kd, imax, fe, fd, targets, meas, limits, dt=DT):
    """AC_PID::update_all with FLTT = 0 (plain floats)."""
    out, e, d, integ = [], 0.0, 0.0, 0.0
    for k, (t, y, lim) in enumerate(zip(targets, meas, limits)):
        if k == 0:
            e, d = t - y, 0.0
        else:
            e_last = e
            e += _alpha(fe, dt) * ((t - y) - e)
            d += _alpha(fd, dt) * ((e - e_last) / dt - d)
        if (not lim) or (integ > 0 and e < 0) or (integ < 0 and e > 0):
            integ = min(max(integ + e * ki * dt, -imax), imax)
        out.append(kp * e + integ + kd * d)
    return np.array(out)


# ---------------------------------------------------------------------------------------------
# 1 + 2: attitude controller timing
# ---------------------------------------------------------------------------------------------

N_ATT = 60
STEP_AT = 5


def _roll_inputs():
    k = np.arange(N_ATT)
    sp = np.where(k >= STEP_AT, math.radians(8.0), 0.0)      # roll setpoint step
    att = 0.01 * np.sin(0.2 * k)                               # measured roll
    p = 0.05 * np.cos(0.3 * k)                                 # measured roll rate
    return sp, att, p


def _ref_roll_angle_loop(sp, att, ff_on, P):
    """Hand transcription of input_euler_angle_roll_pitch_euler_rate_yaw_rad +
    attitude_controller_run_quat for the roll axis (pitch and yaw targets 0): the body-rate
    target the angle loop writes on each tick."""
    tc = P.ATC_INPUT_TC
    acc = P.ATC_ACCEL_R_MAX * math.pi / 18000
    lim = min(max(acc / 2, math.radians(40)), math.radians(720))
    angp = P.ATC_ANG_RLL_P
    tgt, ff, out = att[0], 0.0, []          # first call: the target starts at the attitude
    for k in range(len(sp)):
        if ff_on:
            tgt += ff * DT                  # update_attitude_target (previous call's rate)
            want = _ref_sqrt(sp[k] - tgt, 1 / tc, acc, DT)
            ff = min(max(want, ff - acc * DT), ff + acc * DT)
        else:
            tgt, ff = sp[k], 0.0            # target = setpoint, no feed-forward
        out.append(_ref_sqrt(tgt - att[k], angp, lim, DT) + ff)
    return np.array(out)


def _run_att(att_ctrl, sp, att, p):
    def body(s, x):
        spk, ak, pk = x
        z = jnp.zeros(3)
        e = jnp.stack([ak, 0.0, 0.0])
        obs = Observation(z, z, e, jnp.stack([pk, 0.0, 0.0]), e)
        tq, s = att_ctrl.step(s, obs, AttitudeSetpoint(spk, jnp.asarray(0.0), jnp.asarray(0.0),
                                                      jnp.asarray(14.7)), DT)
        return s, (tq[0], s.pids[0].target, s.pids[0].integrator)
    xs = tuple(jnp.asarray(v) for v in (sp, att, p))
    return [np.asarray(v) for v in jax.jit(lambda xs: jax.lax.scan(body, att_ctrl.init(), xs)[1])(xs)]


@pytest.mark.parametrize("ff_on", [1.0, 0.0])
def test_rate_loop_runs_on_previous_ticks_rate_target(ff_on):
    """run_rate_controller_main precedes update_flight_mode in the fast loop: the rate PID at
    tick k acts on the angle loop's output of tick k-1 (0 on the first tick)."""
    P = ac.make_params(overrides={"ATC_RAT_RLL_FLTT": 0.0, "ATC_RATE_FF_ENAB": ff_on})
    Pf = jax.tree_util.tree_map(float, P)          # the same parameters as host floats
    att_ctrl = ac.ArduAttitudeController.make(P)
    sp, att, p = _roll_inputs()
    torque, pid_target, _ = _run_att(att_ctrl, sp, att, p)
    angle_out = _ref_roll_angle_loop(sp, att, ff_on > 0.5, Pf)
    delayed = np.r_[0.0, angle_out[:-1]]
    np.testing.assert_allclose(pid_target, delayed, rtol=1e-12, atol=1e-14)
    assert np.max(np.abs(angle_out[STEP_AT:STEP_AT + 5])) > 0.01     # the step drives the loop
    # the torque is the rate PID on the delayed target (hand AC_PID), times the full torque
    ref_out = _ref_ac_pid(Pf.ATC_RAT_RLL_P, Pf.ATC_RAT_RLL_I, Pf.ATC_RAT_RLL_D,
                          Pf.ATC_RAT_RLL_IMAX, Pf.ATC_RAT_RLL_FLTE, Pf.ATC_RAT_RLL_FLTD,
                          delayed, p, [False] * N_ATT)
    assert np.max(np.abs(ref_out)) < 1.0                  # no saturation: limit flags stay False
    np.testing.assert_allclose(torque, ref_out * float(att_ctrl.torque_max_nm[0]),
                               rtol=1e-10, atol=1e-14)


def test_ff_disabled_target_is_setpoint_in_the_same_call():
    """ATC_RATE_FF_ENAB = 0: the target is set to the setpoint and the angle loop runs on it in
    the same call, so the rate target of the step tick already reflects the step; the yaw target
    integrates the yaw-rate setpoint before the angle loop too."""
    P = ac.make_params(overrides={"ATC_RATE_FF_ENAB": 0.0})
    a = ac.ArduAttitudeController.make(P)
    z = jnp.zeros(3)
    obs = Observation(z, z, z, z, z)
    s = a.init()
    yaw_rate = 0.4
    lim_rp = min(max(110000 * math.pi / 18000 / 2, math.radians(40)), math.radians(720))
    lim_y = min(max(27000 * math.pi / 18000 / 2, math.radians(10)), math.radians(120))
    for k in range(4):
        roll = math.radians(6.0) if k >= 2 else 0.0
        _, s = a.step(s, obs, AttitudeSetpoint(jnp.asarray(roll), jnp.asarray(-0.02),
                                               jnp.asarray(yaw_rate), jnp.asarray(14.7)), DT)
        assert float(s.rate_target[0]) == pytest.approx(_ref_sqrt(roll, 4.5, lim_rp, DT), abs=1e-15)
        assert float(s.rate_target[1]) == pytest.approx(_ref_sqrt(-0.02, 4.5, lim_rp, DT), rel=1e-12)
        yaw_t = (k + 1) * yaw_rate * DT
        assert float(s.rate_target[2]) == pytest.approx(_ref_sqrt(yaw_t, 4.5, lim_y, DT), rel=1e-12)
        assert float(s.att_target[0]) == pytest.approx(roll)
        assert float(s.att_target[2]) == pytest.approx(yaw_t)
    assert float(s.rate_target[0]) > 0.3     # 6° through the angle P (linear region: 4.5·0.105)


# ---------------------------------------------------------------------------------------------
# 3: AC_PID_Basic (PSC_VELZ)
# ---------------------------------------------------------------------------------------------

def _ref_pid_basic(kp, ki, kd, ff, imax, fe, fd, targets, meas, lneg, lpos, dt=DT):
    """Hand transcription of AC_PID_Basic::update_all(target, meas, dt, limit_neg, limit_pos)."""
    out, e, d, integ = [], 0.0, 0.0, 0.0
    for k, (t, y, ln, lp) in enumerate(zip(targets, meas, lneg, lpos)):
        if k == 0:
            e, d = t - y, 0.0
        else:
            e_last = e
            e += _alpha(fe, dt) * ((t - y) - e)
            d += _alpha(fd, dt) * ((e - e_last) / dt - d)
        if ki != 0:
            if not ((ln and e < 0) or (lp and e > 0)):
                integ = min(max(integ + e * ki * dt, -imax), imax)
        else:
            integ = 0.0
        out.append(kp * e + integ + kd * d + t * ff)
    return np.array(out)


def test_pid_basic_matches_hand_reference():
    rng = np.random.default_rng(3)
    n = 500
    targets = np.cumsum(rng.normal(size=n)) * 0.1
    meas = np.sin(np.arange(n) * 0.02) + 0.02 * rng.normal(size=n)
    lneg, lpos = rng.random(n) < 0.25, rng.random(n) < 0.25
    gains = (5.0, 3.0, 0.05, 0.2, 0.4, 5.0, 5.0)          # kp ki kd ff imax flte fltd
    g = PIDBasicGains.make(*gains)

    def run(g, xs):
        def body(s, x):
            o, s = pid_basic_step(g, s, x[0], x[1], DT, limit_neg=x[2] > 0.5, limit_pos=x[3] > 0.5)
            return s, o
        return jax.lax.scan(body, pid_basic_init(), xs)[1]
    xs = jnp.stack([jnp.asarray(v, float) for v in (targets, meas, lneg, lpos)], 1)
    got = np.asarray(jax.jit(run)(g, xs))
    ref = _ref_pid_basic(*gains, targets, meas, lneg, lpos)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
    # the sequence exercises IMAX and both one-sided limits
    assert np.max(np.abs(ref - _ref_pid_basic(*gains[:4], 1e9, *gains[5:], targets, meas,
                                              lneg, lpos))) > 1e-3
    free = _ref_pid_basic(*gains, targets, meas, [False] * n, [False] * n)
    assert np.max(np.abs(ref - free)) > 1e-3
    # KI = 0 keeps the integrator at zero
    g0 = PIDBasicGains.make(1.0, 0.0, 0.0, 0.0, 10.0)
    o, s = pid_basic_step(g0, pid_basic_init(), 2.0, 0.5, DT)
    assert float(o) == 1.5 and float(s.integrator) == 0.0


def test_pid_basic_error_filter_is_first_order_lowpass():
    """FLTE 5 Hz on a unit step of the error: exactly the backward-Euler discretisation of
    1/(τs + 1), τ = 1/(2π·5 Hz) (scipy), and within its O(dt/τ) bound of the analytic step."""
    from scipy import signal
    tau = 1.0 / (2 * math.pi * 5.0)
    n = 400
    u = np.ones(n)
    u[0] = 0.0                                   # first call resets the filter at zero error
    g = PIDBasicGains.make(1.0, 0.0, 0.0, 0.0, 0.0, flte_hz=5.0, fltd_hz=5.0)

    def body(s, x):
        o, s = pid_basic_step(g, s, x, 0.0, DT)
        return s, (o, s.deriv)
    e, d = (np.asarray(v) for v in jax.lax.scan(body, pid_basic_init(), jnp.asarray(u))[1])
    num, den, _ = signal.cont2discrete(([1.0], [tau, 1.0]), DT, method="backward_diff")
    _, y = signal.dlsim((num[0], den, DT), u)
    np.testing.assert_allclose(e, y[:, 0], rtol=1e-12, atol=1e-14)
    t = np.arange(n) * DT                       # e[k] approximates the step response at k·dt
    _, y_an = signal.step(signal.lti([1.0], [tau, 1.0]), T=t)
    h = DT / tau          # (1 + h)^-k vs e^-kh: largest gap ≈ h/(2e) at t = τ
    np.testing.assert_allclose(e, y_an, atol=1.05 * h / (2 * math.e))
    assert np.max(np.abs(e - y_an)) > 0.5 * h / (2 * math.e)     # the bound is tight
    # the derivative filter (FLTD 5 Hz) low-passes the error's backward difference
    d_ref, dd = [0.0], 0.0
    for k in range(1, n):
        dd += _alpha(5.0) * ((e[k] - e[k - 1]) / DT - dd)
        d_ref.append(dd)
    np.testing.assert_allclose(d, d_ref, rtol=1e-10, atol=1e-12)


def _pos_obs(pos=(0.0, 0.0, 5.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw=0.0):
    e = jnp.asarray([0.0, 0.0, yaw])
    return Observation(jnp.asarray(pos), jnp.asarray(vel), e, jnp.zeros(3), e, jnp.asarray(acc))


def _ref_at(pos=(0.0, 0.0, 5.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0)):
    z = jnp.zeros(3)
    return Reference(jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(acc), jnp.asarray(0.0), z,
                     jnp.asarray(False))


def test_velz_loop_filters_the_velocity_error():
    """update_U_controller: accel target = AC_PID_Basic(P 5, FLTE 5 Hz) of the velocity error
    (the ACCZ PID's target, FLTT = 0, shows it). A step of the reference climb rate reaches the
    acceleration target through the 5 Hz error filter, not at once."""
    pc = ac.ArduPositionController.make()
    s = pc.init()
    a = _alpha(5.0)
    got = []
    for k in range(40):
        vz = 0.8 if k >= 5 else 0.0
        _, s = pc.step(s, _pos_obs(), _ref_at(vel=(0.0, 0.0, vz)), DT)
        got.append(float(s.accz.target))
    k = np.arange(40)
    err = np.where(k >= 5, 0.8 * (1 - (1 - a) ** (k - 4)), 0.0)
    np.testing.assert_allclose(got, 5.0 * err, rtol=1e-12, atol=1e-14)
    # defaults of AC_PosControl.cpp POSCONTROL_VEL_Z_* (Copter)
    P = ac.make_params()
    assert {k: float(getattr(P, f"PSC_VELZ_{k}")) for k in ("P", "I", "D", "FF", "IMAX", "FLTE", "FLTD")} == \
        {"P": 5.0, "I": 0.0, "D": 0.0, "FF": 0.0, "IMAX": 1000.0, "FLTE": 5.0, "FLTD": 5.0}
    assert float(ac.make_params("iris_plus").PSC_VELZ_FLTE) == 5.0


def test_velz_integrator_respects_throttle_limits():
    """PSC_VELZ_I > 0: the integrator may not grow upward while the throttle is at its upper limit
    (AC_PID_Basic limit_pos = motors.limit.throttle_upper)."""
    P = ac.make_params(overrides={"PSC_VELZ_I": 2.0})
    pc = ac.ArduPositionController.make(P)
    s = pc.init()
    _, s = pc.step(s, _pos_obs(), _ref_at(vel=(0.0, 0.0, 1.0)), DT)
    i1 = float(s.velz.integrator)
    assert i1 == pytest.approx(2.0 * 1.0 * DT)
    s_up = dataclasses.replace(s, thr_upper=jnp.asarray(True))
    _, s2 = pc.step(s_up, _pos_obs(), _ref_at(vel=(0.0, 0.0, 1.0)), DT)
    assert float(s2.velz.integrator) == i1                       # held
    _, s3 = pc.step(s, _pos_obs(), _ref_at(vel=(0.0, 0.0, 1.0)), DT)
    assert float(s3.velz.integrator) == pytest.approx(2 * i1)    # grows without the limit


# ---------------------------------------------------------------------------------------------
# 4: AC_PID_2D::update_i and limit_accel_xy
# ---------------------------------------------------------------------------------------------

def test_pid2d_update_i_turns_but_does_not_grow_along_limit():
    dt, ki, imax = 0.1, 1.0, 10.0
    i0 = jnp.asarray([0.0, 1.0])
    lim = jnp.asarray([0.0, 2.0])
    # ΔI = (0.1, 0.1) points along the limit: I + ΔI = (0.1, 1.1) rescaled to the old length 1
    got = np.asarray(pid2d_update_i(i0, jnp.asarray([1.0, 1.0]), ki, imax, dt, lim))
    np.testing.assert_allclose(got, np.array([0.1, 1.1]) / math.hypot(0.1, 1.1), rtol=1e-12)
    # ΔI = (0.1, -0.1) points against the limit: applied in full
    got = np.asarray(pid2d_update_i(i0, jnp.asarray([1.0, -1.0]), ki, imax, dt, lim))
    np.testing.assert_allclose(got, [0.1, 0.9], rtol=1e-12)
    # ΔI perpendicular to the limit (ΔI·limit = 0): applied in full, the length grows
    got = np.asarray(pid2d_update_i(i0, jnp.asarray([1.0, 0.0]), ki, imax, dt, lim))
    np.testing.assert_allclose(got, [0.1, 1.0], rtol=1e-12)
    # no limit vector: free; IMAX caps the length
    got = np.asarray(pid2d_update_i(i0, jnp.asarray([1.0, 1.0]), ki, imax, dt, jnp.zeros(2)))
    np.testing.assert_allclose(got, [0.1, 1.1], rtol=1e-12)
    got = np.asarray(pid2d_update_i(i0, jnp.asarray([0.0, 30.0]), ki, 2.5, dt, jnp.zeros(2)))
    np.testing.assert_allclose(got, [0.0, 2.5], rtol=1e-12)
    # a zero integrator cannot grow along the limit at all
    got = np.asarray(pid2d_update_i(jnp.zeros(2), jnp.asarray([0.0, 1.0]), ki, imax, dt, lim))
    np.testing.assert_allclose(got, [0.0, 0.0], atol=1e-15)


def test_pid2d_step_output():
    g = PID2DGains.make(2.0, 1.0, 0.25, 0.1, 10.0, 5.0, 5.0)
    o, s = pid2d_step(g, pid2d_init(), jnp.asarray([1.0, -0.5]), jnp.asarray([0.2, 0.1]), DT,
                      jnp.zeros(2))
    e = np.array([0.8, -0.6])           # first call: filters reset to the raw error, D = 0
    np.testing.assert_allclose(np.asarray(o), 2 * e + e * DT + 0.1 * np.array([1.0, -0.5]),
                               rtol=1e-12)
    o2, s2 = pid2d_step(g, s, jnp.asarray([1.0, -0.5]), jnp.asarray([0.0, 0.0]), DT, jnp.zeros(2))
    e2 = e + _alpha(5.0) * (np.array([1.0, -0.5]) - e)
    d2 = _alpha(5.0) * (e2 - e) / DT
    np.testing.assert_allclose(np.asarray(s2.error), e2, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(o2), 2 * e2 + (e + e2) * DT + 0.25 * d2
                               + 0.1 * np.array([1.0, -0.5]), rtol=1e-12)


@pytest.mark.parametrize("vel,accel,amax,want,limited", [
    ((1.0, 0.0), (6.0, 8.0), 5.0, (0.0, 5.0), True),        # cross-track alone exceeds: along 0
    ((1.0, 0.0), (6.0, 3.0), 5.0, (4.0, 3.0), True),        # cross kept, along to √(25 - 9)
    ((2.0, 0.0), (-6.0, 3.0), 5.0, (-4.0, 3.0), True),      # braking: along keeps its sign
    ((1.0, 1.0), (3.0, -1.0), 2.0, (math.sqrt(2), -math.sqrt(2)), True),   # oblique velocity
    ((0.0, 0.0), (6.0, 8.0), 5.0, (3.0, 4.0), True),        # no velocity: length limit
    ((1.0, 0.0), (3.0, 3.0), 5.0, (3.0, 3.0), False),       # within the limit: unchanged
    ((1.0, 0.0), (30.0, 3.0), 0.0, (30.0, 3.0), False),     # accel_max 0: no limit
])
def test_limit_accel_xy_hand_cases(vel, accel, amax, want, limited):
    a, lim = limit_accel_xy(jnp.asarray(vel), jnp.asarray(accel), amax)
    np.testing.assert_allclose(np.asarray(a), want, rtol=1e-12, atol=1e-12)
    assert bool(lim) == limited


def test_position_controller_limits_along_track_and_stores_limit_vector():
    """update_NE_controller: limit_accel_xy on the desired velocity keeps the cross-track
    acceleration (here the whole lean budget: roll -30°, pitch 0), and the unlimited target is
    the next tick's AC_PID_2D limit vector."""
    pc = ac.ArduPositionController.make()
    assert math.degrees(math.acos(float(pc.thr_hover) / 0.8)) > 30.0   # althold limit inactive
    ref = _ref_at(vel=(1.0, 0.0, 0.0), acc=(3.0, 20.0, 0.0))
    sp, s = pc.step(pc.init(), _pos_obs(vel=(1.0, 0.0, 0.0)), ref, DT)
    assert float(sp.pitch) == pytest.approx(0.0, abs=1e-12)
    assert float(sp.roll) == pytest.approx(-math.radians(30.0), rel=1e-12)
    np.testing.assert_allclose(np.asarray(s.limit_xy), [3.0, 20.0], rtol=1e-12)
    # next tick: a velocity error whose integrator change points along the limit vector turns
    # the integrator without lengthening it
    s = dataclasses.replace(s, velxy=dataclasses.replace(s.velxy, integrator=jnp.asarray([0.0, 1.0]),
                                                         error=jnp.asarray([1.0, 1.0])))
    _, s2 = pc.step(s, _pos_obs(vel=(0.0, -1.0, 0.0)), ref, DT)
    np.testing.assert_allclose(np.asarray(s2.velxy.error), [1.0, 1.0], rtol=1e-12)
    want = np.array([DT, 1.0 + DT])            # PSC_VELXY_I = 1: ΔI = e·dt
    np.testing.assert_allclose(np.asarray(s2.velxy.integrator), want / np.linalg.norm(want),
                               rtol=1e-12)
    # within the limit the limit vector is zero
    _, s3 = pc.step(pc.init(), _pos_obs(vel=(1.0, 0.0, 0.0)), _ref_at(vel=(1.0, 0.0, 0.0),
                                                                     acc=(1.0, 1.0, 0.0)), DT)
    np.testing.assert_allclose(np.asarray(s3.limit_xy), [0.0, 0.0])


def test_position_controller_runs_every_fast_loop_tick():
    """update_flight_mode is a FAST_TASK (ArduCopter/Copter.cpp): the rollout steps the position
    controller at every attitude tick; the flag is a class constant, not a pytree leaf."""
    pc = ac.ArduPositionController.make()
    assert ac.ArduPositionController.runs_every_attitude_tick is True
    assert len(jax.tree_util.tree_leaves(pc)) == len(ac.ArduCopterParams.names()) + 3


def test_althold_lean_limit_from_throttle():
    """update_althold_lean_angle_max: lean ≤ acos(throttle/0.8), low-passed with ATC_ANG_LIM_TC
    (seeded from the hover throttle), floored at 10°; then min with ANGLE_MAX."""
    pc = dataclasses.replace(ac.ArduPositionController.make(), thr_hover=jnp.asarray(0.75))
    lean = math.acos(0.75 / 0.8)
    assert math.radians(10) < lean < math.radians(30)
    sp, s = pc.step(pc.init(), _pos_obs(), _ref_at(acc=(0.0, -20.0, 0.0)), DT)
    assert float(sp.roll) == pytest.approx(lean, rel=1e-12)      # -y acceleration: roll +
    # the stored limit follows the commanded throttle with TC 1 s
    thr = 0.75 + float(s.accz.integrator) + 0.05 * float(s.accz.error)
    want = lean + DT / (DT + 1.0) * (math.acos(thr / 0.8) - lean)
    assert float(s.lean_max) == pytest.approx(want, rel=1e-12)
    # at high throttle the floor of 10° applies
    pc9 = dataclasses.replace(pc, thr_hover=jnp.asarray(0.9))
    sp, _ = pc9.step(pc9.init(), _pos_obs(), _ref_at(acc=(0.0, -20.0, 0.0)), DT)
    assert float(sp.roll) == pytest.approx(math.radians(10.0), rel=1e-12)


# ---------------------------------------------------------------------------------------------
# purity: jit / vmap / grad, float32
# ---------------------------------------------------------------------------------------------

def _closed_inputs(n, dtype):
    k = jnp.arange(n, dtype=dtype)
    pos = jnp.stack([0.1 * jnp.sin(0.05 * k), -0.05 * k / n, 5.0 + 0.02 * jnp.cos(0.1 * k)], 1)
    vel = jnp.stack([0.3 * jnp.cos(0.05 * k), 0.1 + 0 * k, -0.1 * jnp.sin(0.1 * k)], 1)
    eu = jnp.stack([0.02 * jnp.sin(0.1 * k), -0.03 * jnp.cos(0.07 * k), 0.1 + 0 * k], 1)
    rates = jnp.stack([0.2 * jnp.cos(0.1 * k), 0.1 * jnp.sin(0.07 * k), 0 * k], 1)
    return pos.astype(dtype), vel.astype(dtype), eu.astype(dtype), rates.astype(dtype)


def _cast(tree, dtype):
    return jax.tree_util.tree_map(
        lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def _cascade_loss(P, dtype, n=80, ref=None):
    pc = ac.ArduPositionController.make(P)
    at = ac.ArduAttitudeController.make(P)
    pc, at = _cast(pc, dtype), _cast(at, dtype)
    pos, vel, eu, rates = _closed_inputs(n, dtype)
    ref = _cast(ref or _ref_at(pos=(0.5, 0.0, 5.5), vel=(0.5, 0.0, 0.2)), dtype)

    def body(c, x):
        ps, as_ = c
        p, v, e, r = x
        obs = Observation(p, v, e, r, e, jnp.zeros(3, dtype))
        sp, ps = pc.step(ps, obs, ref, DT)
        tq, as_ = at.step(as_, obs, sp, DT)
        return (ps, as_), (tq, sp.thrust)
    _, (tq, thr) = jax.lax.scan(body, (_cast(pc.init(), dtype), _cast(at.init(), dtype)),
                                (pos, vel, eu, rates))
    return jnp.sum(tq ** 2) + 1e-3 * jnp.sum(thr ** 2), tq


def test_cascade_float32_matches_float64_and_vmaps():
    P = ac.make_params()
    l64, tq64 = jax.jit(lambda P: _cascade_loss(P, jnp.float64))(P)
    l32, tq32 = jax.jit(lambda P: _cascade_loss(P, jnp.float32))(_cast(P, jnp.float32))
    assert tq32.dtype == jnp.float32 and tq64.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(tq32), np.asarray(tq64), rtol=2e-3, atol=2e-5)
    # vmap over a gain
    lv = jax.jit(jax.vmap(lambda g: _cascade_loss(P.replace(PSC_VELZ_P=g), jnp.float64)[0]))(
        jnp.asarray([4.0, 5.0]))
    assert float(lv[1]) == pytest.approx(float(l64), rel=1e-9) and float(lv[0]) != float(lv[1])


@pytest.mark.parametrize("name", ["PSC_VELZ_P", "PSC_VELXY_I", "ATC_ANG_PIT_P", "ATC_RAT_RLL_P"])
def test_cascade_gradient_matches_finite_difference(name):
    P = ac.make_params()
    x0 = float(getattr(P, name))

    def loss(x):
        return _cascade_loss(P.replace(**{name: x}), jnp.float64)[0]
    g = jax.jit(jax.grad(loss))(x0)
    h = 1e-6 * max(1.0, abs(x0))
    f = jax.jit(loss)
    fd = (f(x0 + h) - f(x0 - h)) / (2 * h)
    assert np.isfinite(g) and float(g) == pytest.approx(float(fd), rel=1e-5, abs=1e-12)


def test_cascade_gradient_finite_with_every_limit_active():
    """Far from the reference (lean limit, limit vector, throttle limit, sqrt branches): the
    gradient stays finite in every gain."""
    ref = _ref_at(pos=(40.0, -30.0, 25.0), vel=(3.0, 1.0, 0.5), acc=(1.0, 0.0, 0.0))
    P = ac.make_params()
    _, tq = _cascade_loss(P, jnp.float64, ref=ref)
    g = jax.jit(jax.grad(lambda P: _cascade_loss(P, jnp.float64, ref=ref)[0]))(P)
    assert all(np.isfinite(float(v)) for v in jax.tree_util.tree_leaves(g))
    assert float(jnp.max(jnp.abs(tq))) > 0.0
