"""QFT attitude controller: discretisation, realisation, anti-windup, linear closed loop."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import signal

from sims.controllers.base import AttitudeSetpoint, Observation
from qftjax.linear.kernels import tustin
from sims.controllers.qft_attitude import QFTAttitudeController, pid_form
from qftjax.errors import QFTInputError

DT = 1.0 / 400.0
Z3 = jnp.zeros(3)


def _obs(roll=0.0, pitch=0.0, r=0.0):
    e = jnp.array([roll, pitch, 0.0])
    return Observation(Z3, Z3, e, jnp.array([0.0, 0.0, r]), e)


def _sp(roll=0.0, pitch=0.0):
    return AttitudeSetpoint(jnp.asarray(roll), jnp.asarray(pitch), jnp.asarray(0.0),
                            jnp.asarray(14.7))


def _run(ctrl, refs, angles):
    """Drive ctrl.step over sequences (scan); returns torques (n, 3)."""
    def body(st, xs):
        ref, ang = xs
        tq, st = ctrl.step(st, _obs(ang[0], ang[1]), _sp(ref[0], ref[1]), DT)
        return st, tq
    _, tq = jax.lax.scan(body, ctrl.init(), (refs, angles))
    return tq


_run_jit = jax.jit(_run)


def run_jit(ctrl, refs, angles):
    return np.asarray(_run_jit(ctrl, refs, angles))


@pytest.mark.parametrize("mode", ["error", "derivative"])
def test_discrete_tf_equals_scipy_bilinear(mode):
    c = QFTAttitudeController.from_design(filter_mode=mode)
    num, den = c.realised_tf()
    nz, dz = c.discrete_tf(DT)
    bz, az, _ = signal.cont2discrete((num, den), DT, method="bilinear")
    np.testing.assert_allclose(nz, bz.ravel(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(dz, az, rtol=1e-10, atol=1e-12)
    tn, td = tustin(num, den, DT)
    np.testing.assert_allclose(np.asarray(tn), bz.ravel(), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("prewarp", [None, 12.0])
def test_freqresp_matches_exact_tustin_map_and_continuous(prewarp):
    c = QFTAttitudeController.from_design(prewarp_rad_s=prewarp)
    num, den = c.realised_tf()
    nz, dz = c.discrete_tf(DT)
    w = np.logspace(-1, np.log10(0.9 * np.pi / DT), 200)
    z = np.exp(1j * w * DT)
    hd = np.polyval(nz, z) / np.polyval(dz, z)
    cst = 2 / DT if prewarp is None else prewarp / np.tan(prewarp * DT / 2)
    s_map = cst * (z - 1) / (z + 1)           # exact Tustin map
    hc_mapped = np.polyval(num, s_map) / np.polyval(den, s_map)
    np.testing.assert_allclose(hd, hc_mapped, rtol=1e-9)
    # up to the warping, the discrete response is the continuous one: within 1 % below 50 rad/s
    low = w < 50
    hc = np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
    np.testing.assert_allclose(hd[low], hc[low], rtol=1e-2)
    if prewarp:
        k = np.argmin(np.abs(w - prewarp))
        zp = np.exp(1j * prewarp * DT)
        hp = np.polyval(nz, zp) / np.polyval(dz, zp)
        hcp = np.polyval(num, 1j * prewarp) / np.polyval(den, 1j * prewarp)
        assert abs(hp / hcp - 1) < 1e-9, k


def test_pid_form_and_bad_structures():
    kp, ki, kd = pid_form([0.38, 0.76, 0.38], [1, 0])
    assert (kp, ki, kd) == pytest.approx((0.76, 0.38, 0.38))
    assert pid_form([2.0, 4.0], [2.0, 0.0]) == pytest.approx((1.0, 2.0, 0.0))
    with pytest.raises(QFTInputError):
        QFTAttitudeController.from_design(([1, 1, 1], [1, 1]))
    with pytest.raises(QFTInputError):
        QFTAttitudeController.from_design(prefilter=([1.0], [1.0, -3.0]))   # unstable
    with pytest.raises(QFTInputError):
        QFTAttitudeController.from_design(filter_mode="both")
    from sims.controllers.qft_attitude import AttitudeConfig
    with pytest.raises(QFTInputError) as ei:
        AttitudeConfig.from_dict({"filter_hzz": 20})
    assert ei.value.field == "attitude.filter_hzz"
    with pytest.raises(QFTInputError):
        QFTAttitudeController.from_config(None, None, ([1, 2, 3], [1.0]))


def test_from_config_reads_design_and_loop():
    from qftjax.linear.tf import TransferFunction
    from qftjax.loop import SampledLoop
    c = QFTAttitudeController.from_config(None, SampledLoop(derivative_filter_hz=30.0),
                                          TransferFunction([0.5, 1.0, 0.5], [1.0, 0.0]),
                                          TransferFunction([4.0], [1.0, 4.0]))
    assert float(c.kp) == 1.0 and float(c.filter_hz) == 30.0 and c.filter_mode == "derivative"
    np.testing.assert_allclose(np.asarray(c.pf_num), [0.0, 4.0])


@pytest.mark.parametrize("mode", ["error", "derivative"])
def test_time_domain_realisation_equals_dlsim(mode):
    """The recurrences implement C_d(z)·IPF_d(z) exactly (no saturation)."""
    c = QFTAttitudeController.from_design(filter_mode=mode)
    n = 800
    t = np.arange(n) * DT
    ang = 0.02 * np.sin(7 * t) * (t > 0.01) + 0.01 * np.sin(40 * t)
    ref = np.where(t > 0.2, 0.05, 0.0)
    refs = jnp.stack([jnp.asarray(ref), -jnp.asarray(ref)], 1)
    angs = jnp.stack([jnp.asarray(ang), jnp.zeros(n)], 1)
    tq = run_jit(c, refs, angs)
    nz, dz = c.discrete_tf(DT)
    bp, ap = c.prefilter_discrete(DT)
    _, r = signal.dlsim((bp, ap, DT), ref)
    _, u = signal.dlsim((nz, dz, DT), r.ravel() - ang)
    np.testing.assert_allclose(tq[:, 0], u.ravel(), atol=1e-10)
    _, u2 = signal.dlsim((nz, dz, DT), -r.ravel())
    np.testing.assert_allclose(tq[:, 1], u2.ravel(), atol=1e-10)


def _integ_trace(c, refs):
    def body(st, ref):
        tq, st = c.step(st, _obs(), _sp(ref[0], ref[1]), DT)
        return st, (tq[0], st.integ[0])
    return jax.lax.scan(body, c.init(), refs)[1]


_integ_trace_jit = jax.jit(_integ_trace)


def test_anti_windup_holds_integrator_while_saturated_and_recovers():
    c = QFTAttitudeController.from_design(torque_max_nm=(0.3, 0.3, 0.2), integrator_max_nm=0.2)
    n = 1200
    ref = np.r_[np.full(800, 0.5), np.zeros(400)]       # error 0.5 rad for 2 s: P alone saturates
    refs = jnp.stack([jnp.asarray(ref), jnp.zeros(n)], 1)
    tq, integ = map(np.asarray, _integ_trace_jit(c, refs))
    assert np.all(np.abs(tq) <= 0.3 + 1e-12)
    assert np.all(np.abs(tq[:800]) >= 0.3 - 1e-12)          # saturated throughout
    assert np.max(np.abs(integ[:800])) < 1e-12              # conditional integration: held
    # recovery: after the reference returns, the prefiltered error 0.5·exp(-3t) gives
    # Kp·e + Kd·de/dt = 0.5·(0.76 - 3·0.38) < 0 (continuous), so an unwound controller leaves
    # saturation at once; a wound-up integrator (clamp 0.2 N·m) would keep 0.38 + 0.2 - 0.15 > 0.3.
    t_exit = np.argmax(np.abs(tq[800:]) < 0.3 - 1e-9) * DT
    assert t_exit <= 0.01


def test_integrator_clamp():
    c = QFTAttitudeController.from_design(torque_max_nm=(5.0, 5.0, 0.2), integrator_max_nm=0.2)
    refs = jnp.stack([jnp.full(800, 0.5), jnp.zeros(800)], 1)     # free integral: 0.38 N·m
    tq, integ = map(np.asarray, _integ_trace_jit(c, refs))
    assert np.max(integ) == pytest.approx(0.2, abs=1e-12)
    assert integ[-1] == pytest.approx(0.2, abs=1e-12)
    assert integ[200] == pytest.approx(0.38 * 0.5 * 200 * DT, rel=0.02)   # linear before clamp


def test_gradients_match_finite_differences():
    ref = jnp.stack([jnp.where(jnp.arange(200) > 20, 0.1, 0.0), jnp.zeros(200)], 1)
    ang = jnp.stack([0.01 * jnp.sin(jnp.arange(200) * 0.05), jnp.zeros(200)], 1)

    def loss(kp, ki, kd, fhz):
        c = dataclasses.replace(QFTAttitudeController.from_design(), kp=kp, ki=ki, kd=kd,
                                filter_hz=fhz)
        return jnp.sum(_scan_torque(c, ref, ang) ** 2)
    x0 = (0.76, 0.38, 0.38, 20.0)
    g = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*x0)
    loss = jax.jit(loss)
    for i in range(4):
        h = 1e-6 * max(1.0, abs(x0[i]))
        xp = list(x0); xm = list(x0)
        xp[i] += h; xm[i] -= h
        fd = (loss(*xp) - loss(*xm)) / (2 * h)
        assert np.isfinite(g[i])
        assert abs(g[i] - fd) <= 1e-5 * max(1.0, abs(fd)), (i, g[i], fd)


def _scan_torque(c, refs, angles):
    def body(st, xs):
        ref, a = xs
        tq, st = c.step(st, _obs(a[0], a[1]), _sp(ref[0], ref[1]), DT)
        return st, tq[0]
    return jax.lax.scan(body, c.init(), (refs, angles))[1]


def _pitch_plant_ss(iyy=0.029, tau_m=0.03):
    """ZOH discretisation of P(s) = 1/(Iyy s² (τ s + 1)), state space."""
    a, b, cc, d = signal.tf2ss([1.0], np.polymul([iyy, 0, 0], [tau_m, 1.0]))
    ad, bd, cd, dd, _ = signal.cont2discrete((a, b, cc, d), DT, method="zoh")
    return ad, bd, cd, dd


def test_linear_closed_loop_step_matches_frequency_domain_prediction():
    """Controller in a loop with the ZOH pitch plant vs the closed-loop TF by polynomials."""
    c = QFTAttitudeController.from_design(torque_max_nm=(50.0, 50.0, 1.0))
    ad, bd, cd, dd = _pitch_plant_ss()
    n = 1200
    step_rad = np.deg2rad(5.0)

    ref = np.where(np.arange(n) >= 1, step_rad, 0.0)    # 0 on the first tick (prefilter at rest)

    def loop(c):
        def body(carry, r):
            st, x = carry
            y = (cd @ x)[0]
            tq, st = c.step(st, _obs(0.0, y), _sp(0.0, r), DT)
            x = ad @ x + bd[:, 0] * tq[1]
            return (st, x), y
        x0 = jnp.zeros(ad.shape[0])
        return jax.lax.scan(body, (c.init(), x0), jnp.asarray(ref))[1]
    y_sim = np.asarray(jax.jit(loop)(c))
    # prediction: T(z) = IPF_d · C_d P_d / (1 + C_d P_d), P_d = ZOH plant (y[k] is read before
    # u[k] acts, the ZOH model's own timing), in state space (python-control) for conditioning
    import control
    cn, cdn = c.discrete_tf(DT)
    fn, fd = c.prefilter_discrete(DT)
    loop_ss = control.ss(control.tf(cn, cdn, DT)) * control.ss(ad, bd, cd, dd, DT)
    t_ss = control.ss(control.tf(fn, fd, DT)) * control.feedback(loop_ss, 1)
    y_pred = control.forced_response(t_ss, np.arange(n) * DT, ref).outputs
    np.testing.assert_allclose(y_sim, y_pred.ravel(), atol=1e-9 * step_rad + 1e-12)
    # and the step is well-behaved: settles near the setpoint
    assert abs(y_sim[-1] / step_rad - 1) < 0.02


def test_simulator_gimbal_pitch_step_matches_linear_prediction():
    """Nonlinear simulator (gimbal, nominal plant, no noise/wind) vs the discretised linear loop."""
    import control
    from sims.vehicle.params import VehicleConfig
    from sims.rollout import ControllerStack, SimConfig, simulate
    from sims.controllers.fuzzy_position import default_controller
    from sims.trajectory import TrajectoryBuilder
    from sims.environment.wind import WindConfig, make_wind_cases

    step = np.deg2rad(5.0)
    cfg = SimConfig(duration_s=2.0, mode="gimbal", sensor_noise=False, turbulence=False,
                    dtype="float64", record_every=1, pos_rate_hz=400.0)
    vc = VehicleConfig()
    p = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], vc.nominal_params())
    wind = make_wind_cases(WindConfig(mean_speed_kmh=0.0, mean_speed_spread_kmh=0.0,
                                      turbulence="none"), 1, cfg.dt_att, dtype=jnp.float64)
    traj = TrajectoryBuilder((0.0, 0.0, 1.0)).attitude(0.0, 0.0, DT).attitude(0.0, step, 2.0).build()
    c = QFTAttitudeController.from_design()
    res = simulate(p, wind, ControllerStack(default_controller(), c), traj, cfg=cfg)
    y_sim = np.asarray(res.series["euler"][0, :, 1])            # pitch after each tick
    nom = vc.nominal_dict()
    iyy, tau_m, fr = nom["iyy"], nom["tau_m"], cfg.gimbal_friction
    plant = control.c2d(control.ss(control.tf([1.0], np.polymul([iyy, fr, 0.0], [tau_m, 1.0]))),
                        DT, "zoh")
    cn, cdn = c.discrete_tf(DT)
    fn, fd = c.prefilter_discrete(DT)
    t_ss = control.ss(control.tf(fn, fd, DT)) * control.feedback(
        control.ss(control.tf(cn, cdn, DT)) * plant, 1)
    n = y_sim.shape[0] + 1
    ref = np.where(np.arange(n) >= 1, step, 0.0)
    y_lin = control.forced_response(t_ss, np.arange(n) * DT, ref).outputs[1:]   # after each tick
    err = np.max(np.abs(y_sim - y_lin)) / step
    print(f"max |sim - linear| / step = {err:.2e}")
    assert err < 1e-3, err
    assert abs(y_sim[-1] / step - 1) < 0.05


@pytest.mark.slow
def test_gradient_through_simulator_matches_finite_difference():
    from sims.controllers.fuzzy_position import default_controller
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

    def loss(kp):
        c = dataclasses.replace(QFTAttitudeController.from_design(), kp=kp)
        r = rollout(p, w, ControllerStack(default_controller(), c), tab, Disturbance(), cfg,
                    jax.random.key(0))
        return jnp.sum(r.metrics["pos_mse_m2"]) + jnp.sum(r.metrics["att_mse_rad2"])
    g = jax.jit(jax.grad(loss))(0.76)
    f = jax.jit(loss)
    fd = (f(0.76 + 1e-5) - f(0.76 - 1e-5)) / 2e-5
    assert np.isfinite(g) and g == pytest.approx(float(fd), rel=1e-5)
