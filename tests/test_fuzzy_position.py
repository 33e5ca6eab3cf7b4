"""Fuzzy position controllers: sign conventions against the 6-DOF model, config parsing, JAX contract."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.controllers.base import Observation, Reference
from sims.controllers.fuzzy_position import (GRAVITY, FuzzyPositionConfig,
                                               FuzzyPositionController, default_controller)
from qftjax.errors import QFTInputError
from qftjax.fuzzy import recon_rules
from sims.vehicle import dynamics as D
from sims.vehicle.params import make_params

Z3 = jnp.zeros(3)


def _obs(pos=Z3, vel=Z3, yaw=0.0, dtype=jnp.float64):
    a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return Observation(pos=a(pos), vel=a(vel), euler=a([0.0, 0.0, yaw]), rates=a(Z3),
                       euler_filt=a(Z3))


def _ref(pos=Z3, vel=Z3, yaw=0.0, euler=Z3, att=False, dtype=jnp.float64):
    a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return Reference(pos=a(pos), vel=a(vel), acc=a(Z3), yaw=a(yaw), euler=a(euler),
                     use_attitude_ref=jnp.asarray(att))


_step = jax.jit(lambda c, o, r: c.step(c.init(), o, r, 0.01)[0])


def test_commands_accelerate_toward_the_reference_in_the_6dof_model():
    """Fly the commanded attitude and thrust in sims.vehicle: acceleration reduces the error."""
    ctrl = default_controller()
    p = make_params()
    rng = np.random.default_rng(0)
    for _ in range(12):
        yaw = rng.uniform(-math.pi, math.pi)
        err = rng.uniform(-3, 3, 3)
        sp = _step(ctrl, _obs(yaw=yaw), _ref(pos=err, yaw=yaw))
        om = jnp.sqrt(sp.thrust / (4 * p.b))
        x = D.PlantState((0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                         D.quat_from_euler(sp.roll, sp.pitch, jnp.asarray(yaw)), (0.0, 0.0, 0.0),
                         (om, om, om, om))
        acc = np.array(D.derivative(p, x, (om,) * 4, D.Env.zero(jnp.float64)).vel)
        assert acc[:2] @ err[:2] > 0, (yaw, err, acc)
        assert np.sign(acc[2]) == np.sign(err[2])
        # the horizontal acceleration points roughly along the horizontal error
        cosang = acc[:2] @ err[:2] / np.linalg.norm(acc[:2]) / np.linalg.norm(err[:2])
        assert cosang > 0.7


def test_defaults_are_the_recon_universes():
    ctrl = default_controller()
    assert float(ctrl.x.err_gain) == pytest.approx(1 / 4) and float(ctrl.z.err_gain) == 0.5
    assert float(ctrl.y.rate_gain) == pytest.approx(1 / 2) and float(ctrl.z.rate_gain) == 1.0
    assert float(ctrl.x.out_gain) == pytest.approx(math.radians(15))
    mg = 1.5 * GRAVITY
    assert float(ctrl.z.out_offset) == pytest.approx(mg)
    assert float(ctrl.z.out_gain) == pytest.approx(0.3 * mg)
    assert ctrl.x.rules == recon_rules() and ctrl.x.defuzz == "centroid"
    # zero error: level, hover thrust, yaw-rate setpoint 0
    sp = _step(ctrl, _obs(yaw=0.3), _ref(yaw=1.0))
    assert abs(float(sp.roll)) < 1e-12 and abs(float(sp.pitch)) < 1e-12
    assert float(sp.thrust) == pytest.approx(mg) and float(sp.yaw_rate) == 0.0
    # saturation far away stays inside the output universes
    sp = _step(ctrl, _obs(), _ref(pos=[100.0, -100.0, 100.0], vel=[5.0, -5.0, 5.0]))
    assert 0 < float(sp.pitch) < math.radians(15) and 0 < float(sp.roll) < math.radians(15)
    assert mg < float(sp.thrust) < 1.3 * mg


def test_attitude_reference_mode_and_yaw_hold():
    ctrl = FuzzyPositionConfig.from_dict({"yaw_p": 2.0}).build()
    sp = _step(ctrl, _obs(yaw=3.0), _ref(pos=[1.0, 1.0, 0.0], yaw=-3.0, euler=[0.1, -0.2, 0.0],
                                         att=True))
    assert float(sp.roll) == pytest.approx(0.1) and float(sp.pitch) == pytest.approx(-0.2)
    assert float(sp.yaw_rate) == pytest.approx(2.0 * (2 * math.pi - 6.0))   # wrapped


def test_float32_simulation_path_and_gradients():
    ctrl = default_controller()
    sp = _step(ctrl.astype(jnp.float32), _obs(dtype=jnp.float32),
               _ref(pos=[1.0, 0.5, 0.2], dtype=jnp.float32))
    assert sp.pitch.dtype == jnp.float32 and sp.thrust.dtype == jnp.float32

    # (inputs avoid midpoints between breakpoints: equal clip levels there are a true kink)
    def loss(c):
        sp = c.step((), _obs(vel=[0.3, -0.1, 0.07]), _ref(pos=[1.3, 0.7, 0.3]), 0.01)[0]
        return sp.pitch ** 2 + sp.roll ** 2 + (sp.thrust / 10) ** 2
    g = jax.jit(jax.grad(loss))(ctrl)
    leaves = jax.tree_util.tree_leaves(g)
    assert all(np.all(np.isfinite(v)) for v in leaves)
    for axis in (g.x, g.y, g.z):
        assert np.any(np.asarray(axis.err_bp) != 0) and float(axis.out_gain) != 0
    # central finite difference on one gain
    eps = 1e-6
    bump = lambda d: FuzzyPositionController(  # noqa: E731
        ctrl.x.__class__(ctrl.x.err_bp, ctrl.x.rate_bp, ctrl.x.out_bp, ctrl.x.err_gain + d,
                         ctrl.x.rate_gain, ctrl.x.out_gain, ctrl.x.out_offset, ctrl.x.rules,
                         ctrl.x.defuzz, ctrl.x.out_range), ctrl.y, ctrl.z, ctrl.yaw_p)
    fd = (loss(bump(eps)) - loss(bump(-eps))) / (2 * eps)
    assert float(g.x.err_gain) == pytest.approx(float(fd), rel=1e-5, abs=1e-9)


def test_config_parsing_and_errors():
    cfg = FuzzyPositionConfig.from_dict({
        "mass_kg": 2.0,
        "x": {"error_range_m": 3.0, "output_range_deg": [-10, 10], "defuzz": "bisector",
              "error_breakpoints": [-1, -0.3, 0, 0.3, 1]},
        "z": {"output_range_hover": [0.8, 1.2]}})
    c = cfg.build()
    assert float(c.x.err_gain) == pytest.approx(1 / 3) and c.x.defuzz == "bisector"
    assert float(c.z.out_offset) == pytest.approx(2.0 * GRAVITY)
    assert float(c.z.out_gain) == pytest.approx(0.2 * 2.0 * GRAVITY)
    assert float(cfg.build(mass_kg=1.0).z.out_offset) == pytest.approx(GRAVITY)
    bad = [({"q": 1}, "fuzzy.q"), ({"x": {"error_range": 4}}, "fuzzy.x.error_range"),
           ({"z": {"output_range_deg": [-1, 1]}}, "fuzzy.z.output_range_deg"),
           ({"y": {"rate_range_m_s": -1}}, "fuzzy.y.rate_range_m_s"),
           ({"x": {"rules": [[0] * 5] * 4}}, "fuzzy.x.rules"),
           ({"x": {"output_breakpoints": [0, 1, 2, 3, 3]}}, "fuzzy.x.output_breakpoints"),
           ({"z": {"output_range_hover": [0.0, 1.2]}}, "fuzzy.z.output_range_hover"),
           ({"x": {"defuzz": "mom"}}, "fuzzy.x.defuzz"), ({"yaw_p": "a"}, "fuzzy.yaw_p"),
           ({"mass_kg": 0}, "fuzzy.mass_kg")]
    for d, name in bad:
        with pytest.raises(QFTInputError) as exc:
            FuzzyPositionConfig.from_dict(d)
        assert exc.value.field == name


@pytest.mark.slow
def test_closed_loop_step_with_yaw_converges_in_the_simulator():
    """Default fuzzy position loop + the simulator's PID attitude loop: a (2, -1.5, 1) m step at
    yaw 0.7 rad settles without divergence (no wind, no noise, nominal plant, float32)."""
    from sims.controllers.simple_pid import PIDAttitude
    from sims.rollout import ControllerStack, SimConfig, simulate
    from sims.trajectory import TrajectoryBuilder
    from sims.environment.wind import WindConfig, make_wind_cases

    f32 = jnp.float32
    cfg = SimConfig(duration_s=8.0, sensor_noise=False, turbulence=False, record_every=25)
    wind = make_wind_cases(WindConfig(turbulence="none", mean_speed_spread_kmh=0.0,
                                      mean_speed_kmh=0.0), 1, cfg.dt_att, dtype=f32)
    target = np.array([2.0, -1.5, 6.0])
    traj = TrajectoryBuilder((0.0, 0.0, 5.0), yaw=0.7).hold(0.5).step_to(tuple(target), 8.0).build(f32)
    stack = ControllerStack(default_controller().astype(f32), PIDAttitude())
    res = simulate(make_params({"mass": np.array([1.5])}, dtype=f32), wind, stack, traj, cfg=cfg)
    assert int(res.status[0]) == 0
    pos = np.asarray(res.series["pos"])[0]
    t = np.asarray(res.series["t"]).ravel()
    final = pos[-1]
    assert np.linalg.norm(final[:2] - target[:2]) < 0.05 and abs(final[2] - target[2]) < 0.05
    # no significant overshoot along x and y (the fuzzy rule table is PD-like)
    assert pos[:, 0].max() < target[0] + 0.1 and pos[:, 1].min() > target[1] - 0.1
    # half of the horizontal step is covered within 3 s
    half = t[np.argmax(np.linalg.norm(pos[:, :2], axis=1) > 0.5 * np.linalg.norm(target[:2]))]
    assert 0.5 < half < 3.5


@pytest.mark.parametrize("yaw", [0.0, 0.9, -2.4])
def test_acceleration_feedforward_leans_for_the_reference_acceleration(yaw):
    """With zero errors, ff = 1 commands the attitude and thrust whose thrust vector (scipy
    rotation, ZYX) gives exactly the reference acceleration; ff = 0.5 half of the horizontal lean's
    tangent; without ff the commands do not depend on the reference acceleration."""
    from dataclasses import replace
    from scipy.spatial.transform import Rotation
    m = 1.5
    base = default_controller(m)
    acc = np.array([1.7, -2.3, 0.4])
    obs = _obs(yaw=yaw)
    ref = Reference(pos=Z3, vel=Z3, acc=jnp.asarray(acc), yaw=jnp.asarray(yaw), euler=Z3,
                    use_attitude_ref=jnp.asarray(False))
    sp0 = _step(base, obs, _ref(yaw=yaw))
    assert float(_step(base, obs, ref).pitch) == float(sp0.pitch)
    ctrl = replace(base, ff=jnp.ones(3), ff_mass_kg=jnp.asarray(m))
    sp = _step(ctrl, obs, ref)
    roll, pitch = float(sp.roll) - float(sp0.roll), float(sp.pitch) - float(sp0.pitch)
    b3 = Rotation.from_euler("ZYX", [yaw, pitch, roll]).apply([0.0, 0.0, 1.0])
    a_h = GRAVITY * b3[:2] / b3[2]          # horizontal acceleration at vertical balance
    np.testing.assert_allclose(a_h, acc[:2], rtol=1e-9, atol=1e-12)
    assert float(sp.thrust) - float(sp0.thrust) == pytest.approx(m * acc[2], rel=1e-12)
    half = _step(replace(ctrl, ff=jnp.full(3, 0.5)), obs, ref)
    b3h = Rotation.from_euler("ZYX", [yaw, float(half.pitch) - float(sp0.pitch),
                                      float(half.roll) - float(sp0.roll)]).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(GRAVITY * b3h[:2] / b3h[2], 0.5 * acc[:2], rtol=1e-9, atol=1e-12)


def test_acceleration_feedforward_config():
    c = FuzzyPositionConfig.from_dict({"x": {"acceleration_feedforward": 1.0},
                                       "y": {"acceleration_feedforward": 0.5}}).build(1.2)
    np.testing.assert_allclose(np.asarray(c.ff), [1.0, 0.5, 0.0])
    assert float(c.ff_mass_kg) == pytest.approx(1.2)
    assert FuzzyPositionConfig.from_dict({}).build().ff is None
    for v in (-0.1, 2.5, "1", float("nan"), True):
        with pytest.raises(QFTInputError, match="fuzzy.z.acceleration_feedforward"):
            FuzzyPositionConfig.from_dict({"z": {"acceleration_feedforward": v}})
