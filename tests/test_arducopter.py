"""ArduCopter baseline: sqrt controller, AC_PID, input shaping, lean angles, presets, .param files."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.controllers import arducopter as ac
from sims.controllers.ac_pid import PIDGains, pid_init, pid_step
from sims.controllers.base import AttitudeSetpoint, Observation
from sims.controllers.discrete import sqrt_controller
from qftjax.errors import QFTInputError

DT = 1.0 / 400.0


def _ref_sqrt_controller(error, p, lim, dt):
    """Line-by-line transcription of AP_Math/control.cpp sqrt_controller (ArduPilot 4.x)."""
    if lim <= 0:
        rate = error * p
    elif p == 0:
        rate = math.sqrt(2 * lim * error) if error > 0 else (
            -math.sqrt(2 * lim * -error) if error < 0 else 0.0)
    else:
        linear_dist = lim / p ** 2
        if error > linear_dist:
            rate = math.sqrt(2 * lim * (error - linear_dist / 2))
        elif error < -linear_dist:
            rate = -math.sqrt(2 * lim * (-error - linear_dist / 2))
        else:
            rate = error * p
    if dt > 0:
        rate = min(max(rate, -abs(error) / dt), abs(error) / dt)
    return rate


def test_sqrt_controller_matches_ardupilot_formula():
    rng = np.random.default_rng(0)
    f = jax.jit(sqrt_controller, static_argnums=3)
    for _ in range(300):
        e = rng.normal() * rng.choice([0.001, 0.1, 1.0, 5.0])
        p = rng.choice([0.0, 1.0, 4.5, 6.67])
        lim = rng.choice([0.0, 2.5, 9.6, 19.2])
        dt = float(rng.choice([DT, 0.01, 0.5]))
        got = float(f(e, p, lim, dt))
        assert got == pytest.approx(_ref_sqrt_controller(e, p, lim, dt), rel=1e-12, abs=1e-15)


def _ref_ac_pid(kp, ki, kd, imax, ft, fe, fd, targets, meas, dt, limits):
    """Hand transcription of AC_PID::update_all + update_i (plain floats)."""
    alpha = lambda fc: 1.0 if fc <= 0 else dt / (dt + 1 / (2 * math.pi * fc))  # noqa: E731
    out, first = [], True
    t_f = e_f = d_f = integ = 0.0
    for t, y, lim in zip(targets, meas, limits):
        if first:
            t_f, e_f, d_f, first = t, t - y, 0.0, False
        else:
            e_last = e_f
            t_f += alpha(ft) * (t - t_f)
            e_f += alpha(fe) * ((t_f - y) - e_f)
            d_f += alpha(fd) * ((e_f - e_last) / dt - d_f)
        if ki != 0:
            if (not lim) or (integ > 0 and e_f < 0) or (integ < 0 and e_f > 0):
                integ = min(max(integ + e_f * ki * dt, -imax), imax)
        else:
            integ = 0.0
        out.append(kp * e_f + integ + kd * d_f)
    return np.array(out)


def test_ac_pid_matches_hand_reference():
    rng = np.random.default_rng(1)
    n = 400
    targets = np.cumsum(rng.normal(size=n)) * 0.05
    meas = np.sin(np.arange(n) * 0.03) + 0.01 * rng.normal(size=n)
    limits = rng.random(n) < 0.2
    g = PIDGains.make(0.135, 0.9, 0.0036, 0.5, fltt_hz=20.0, flte_hz=2.5, fltd_hz=20.0)

    def run(g, xs):
        def body(s, x):
            o, s = pid_step(g, s, x[0], x[1], DT, limit=x[2] > 0.5)
            return s, o
        return jax.lax.scan(body, pid_init(), xs)[1]
    xs = jnp.stack([jnp.asarray(targets), jnp.asarray(meas), jnp.asarray(limits, float)], 1)
    got = np.asarray(jax.jit(run)(g, xs))
    ref = _ref_ac_pid(0.135, 0.9, 0.0036, 0.5, 20.0, 2.5, 20.0, targets, meas, DT, limits)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
    # the integrator limit is active somewhere in this sequence (the test exercises IMAX)
    ref_noimax = _ref_ac_pid(0.135, 0.9, 0.0036, 1e9, 20.0, 2.5, 20.0, targets, meas, DT, limits)
    assert np.max(np.abs(ref - ref_noimax)) > 1e-3
    # one hand-computed tick: first update, P only on the raw error
    o, _ = pid_step(g, pid_init(), 1.0, 0.2, DT)
    assert float(o) == pytest.approx(0.135 * 0.8 + 0.9 * 0.8 * DT)


def test_presets_and_overrides():
    d = ac.make_params()
    assert float(d.ATC_RAT_PIT_P) == 0.135 and float(d.ATC_ANG_PIT_P) == 4.5
    assert float(d.ATC_ACCEL_Y_MAX) == 27000 and float(d.PSC_VELXY_D) == 0.25
    i = ac.make_params("iris_plus")
    assert float(i.ATC_RAT_RLL_D) == 0.01125 and float(i.ATC_RAT_PIT_P) == 0.126
    assert float(i.PSC_VELXY_I) == 0.5 and float(i.ATC_ANG_RLL_P) == 11.25
    o = ac.make_params("iris_plus", {"ATC_RAT_PIT_P": 0.2})
    assert float(o.ATC_RAT_PIT_P) == 0.2
    with pytest.raises(QFTInputError):
        ac.make_params("iris")
    with pytest.raises(QFTInputError):
        ac.make_params(overrides={"ATC_RAT_PIT_PP": 1.0})
    with pytest.raises(QFTInputError):
        ac.make_params(overrides={"ATC_RAT_PIT_P": "fast"})
    with pytest.raises(QFTInputError):
        ac.ArduCopterConfig.from_dict({"preset": "iris_plus", "gains": {}})


def test_param_file_parser():
    text = """# Iris+ tuned
ATC_RAT_PIT_P,0.126
ATC_RAT_PIT_I  0.126   # same as P
ATC_RAT_PIT_D\t0.008325
FRAME_CLASS,1
SERIAL0_BAUD 115
"""
    vals, unknown = ac.parse_param_text(text)
    assert vals == {"ATC_RAT_PIT_P": 0.126, "ATC_RAT_PIT_I": 0.126, "ATC_RAT_PIT_D": 0.008325}
    assert unknown == ["FRAME_CLASS", "SERIAL0_BAUD"]
    pos, att = ac.from_config(ac.ArduCopterConfig.from_dict({"preset": "arducopter_default"}, vals))
    assert float(att.params.ATC_RAT_PIT_D) == 0.008325
    with pytest.raises(QFTInputError) as ei:
        ac.parse_param_text("ATC_RAT_PIT_P,abc\n")
    assert "ATC_RAT_PIT_P" in ei.value.field
    with pytest.raises(QFTInputError):
        ac.parse_param_text("ATC_RAT_PIT_P 1 2\n")
    with pytest.raises(QFTInputError):
        ac.parse_param_text("ATC_RAT_PIT_P nan\n")


def _rotmat_zyx(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                              np.cos(yaw), np.sin(yaw))
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


@pytest.mark.parametrize("a,yaw", [((2.0, 0.0), 0.0), ((0.0, -1.5), 0.3), ((1.0, 2.0), -2.0)])
def test_accel_to_lean_is_exact_inverse_of_thrust_direction(a, yaw):
    roll, pitch, limited = ac.accel_to_lean(jnp.asarray(a), yaw, math.radians(30))
    thrust_dir = _rotmat_zyx(float(roll), float(pitch), yaw) @ np.array([0, 0, 1.0])
    horiz = thrust_dir[:2] / thrust_dir[2] * 9.80665
    np.testing.assert_allclose(horiz, a, atol=1e-9)
    assert not bool(limited)
    # the lean limit caps the horizontal acceleration at g·tan(30°)
    _, _, lim = ac.accel_to_lean(jnp.asarray(a) * 10, yaw, math.radians(30))
    assert bool(lim)


def _obs(euler=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0)):
    z = jnp.zeros(3)
    e = jnp.asarray(euler, float)
    return Observation(z, z, e, jnp.asarray(rates, float), e)


def test_input_shaping_limits_acceleration_and_follows_time_constant():
    att = ac.ArduAttitudeController.make()
    step = math.radians(5.0)
    sp = AttitudeSetpoint(jnp.asarray(step), jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(14.7))

    def run(att):
        def body(s, _):
            _, s = att.step(s, _obs(), sp, DT)    # attitude held at 0 (measurement), open loop
            return s, (s.att_target[0], s.rate_ff[0])
        return jax.lax.scan(body, att.init(), None, length=400)[1]
    tgt, rate = map(np.asarray, jax.jit(run)(att))
    acc_max = 110000 * math.pi / 18000
    assert np.all(np.diff(np.r_[0.0, rate]) <= acc_max * DT * (1 + 1e-9))
    assert np.all(np.diff(tgt) >= -1e-15) and tgt[-1] == pytest.approx(step, rel=3e-3)
    # 5° lies in the linear region (lim/p² = 24.8° ≫ 5°), so the target is first order with
    # TC = 0.15 s delayed by the ~12-tick rate ramp: 63 % at TC + ramp/2 ≈ 0.165 s
    t63 = np.argmax(tgt >= (1 - math.exp(-1)) * step) * DT
    assert t63 == pytest.approx(0.15 + 0.5 * (step / 0.15) / (acc_max * DT) * DT, abs=0.01)


def test_attitude_gradients_finite():
    sp = AttitudeSetpoint(jnp.asarray(0.1), jnp.asarray(-0.05), jnp.asarray(0.0), jnp.asarray(14.7))

    def loss(rat_p):
        params = ac.make_params().replace(ATC_RAT_RLL_P=rat_p)
        a = ac.ArduAttitudeController.make(params)
        def body(s, k):
            tq, s = a.step(s, _obs(rates=(0.01 * k, 0.0, 0.0)), sp, DT)
            return s, tq
        return jnp.sum(jax.lax.scan(body, a.init(), jnp.arange(50.0))[1] ** 2)
    g = jax.grad(loss)(0.135)
    h = 1e-6
    fd = (loss(0.135 + h) - loss(0.135 - h)) / (2 * h)
    assert np.isfinite(g) and g == pytest.approx(float(fd), rel=1e-5)


@pytest.mark.slow
def test_gradient_through_simulator_matches_finite_difference():
    import dataclasses
    from sims.environment.disturbances import Disturbance
    from sims.vehicle.params import VehicleConfig
    from sims.rollout import ControllerStack, SimConfig, reference_table, rollout
    from sims.trajectory import TrajectoryBuilder
    from sims.environment.wind import WindConfig, make_wind_cases

    cfg = SimConfig(duration_s=0.3, dtype="float64", sensor_noise=False, turbulence=False)
    p = VehicleConfig().sample_params(2, seed=0, dtype=jnp.float64)
    w = make_wind_cases(WindConfig(), 2, cfg.dt_att, dtype=jnp.float64)
    tab = reference_table(TrajectoryBuilder((0, 0, 5)).move_to((1, 0, 5), 1.5, 2.5)
                          .build(jnp.float64), cfg)
    pos, att = ac.from_config(ac.ArduCopterConfig())

    def loss(g):
        P = ac.make_params().replace(ATC_RAT_PIT_P=g)
        st = ControllerStack(dataclasses.replace(pos, params=P), dataclasses.replace(att, params=P))
        r = rollout(p, w, st, tab, Disturbance(), cfg, jax.random.key(0))
        return jnp.sum(r.metrics["pos_mse_m2"]) + jnp.sum(r.metrics["att_mse_rad2"])
    g = jax.jit(jax.grad(loss))(0.135)
    f = jax.jit(loss)
    fd = (f(0.135 + 1e-5) - f(0.135 - 1e-5)) / 2e-5
    assert np.isfinite(g) and g == pytest.approx(float(fd), rel=1e-5)
