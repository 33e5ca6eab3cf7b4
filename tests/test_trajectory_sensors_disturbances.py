"""Reference trajectories (acceleration-limited legs), sensors (noise, 20 Hz low-pass) and the
hanging-mass / gimbal disturbance."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.environment.disturbances import hanging_mass
from qftjax.errors import QFTInputError
from sims.vehicle import Env, derivative, hover_state, make_params
from sims.sensors import SensorConfig, sense
from sims.trajectory import TrajectoryBuilder, square_waypoints


def test_waypoint_legs_respect_speed_and_acceleration():
    pts = square_waypoints(20.0, 5.0)
    tr = TrajectoryBuilder((0.0, 0.0, 5.0)).hold(1.0).waypoints(pts, 1.5, 1.0, hold_s=0.5).build(
        jnp.float64)
    t = np.linspace(0, tr.duration + 2, 20001)
    r = jax.vmap(tr.at)(jnp.asarray(t))
    pos, vel, acc = (np.asarray(a) for a in (r.pos, r.vel, r.acc))
    assert np.linalg.norm(vel, axis=1).max() <= 1.5 + 1e-9
    assert np.linalg.norm(acc, axis=1).max() <= 1.0 + 1e-9
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.diff(pos, axis=0) / dt, 0.5 * (vel[1:] + vel[:-1]), atol=2e-3)
    assert np.max(np.linalg.norm(np.diff(pos, axis=0), axis=1)) < 2 * 1.5 * dt   # continuous
    np.testing.assert_allclose(pos[-1], pts[-1], atol=1e-12)
    # 10 m legs at 1.5 m/s with 1 m/s^2: 10/1.5 + 1.5 s each, plus holds
    assert math.isclose(tr.duration, 1.0 + 8 * (10 / 1.5 + 1.5 + 0.5), rel_tol=1e-12)
    # every waypoint is visited (at rest) during its hold
    for p in pts:
        assert np.min(np.linalg.norm(pos - np.array(p), axis=1)) < 1e-9


def test_short_leg_is_triangular_and_attitude_steps():
    tr = TrajectoryBuilder().move_to((0.5, 0, 0), 2.0, 1.0).attitude(0.0, math.radians(15), 2.0).build(
        jnp.float64)
    assert math.isclose(float(tr.dur[0]), 2 * math.sqrt(0.5), rel_tol=1e-12)
    r = tr.at(3.0)
    assert bool(r.use_attitude_ref) and math.isclose(float(r.euler[1]), math.radians(15))
    assert not bool(tr.at(0.1).use_attitude_ref)
    with pytest.raises(QFTInputError):
        TrajectoryBuilder().move_to((1, 0, 0), -1.0, 1.0)
    with pytest.raises(QFTInputError):
        TrajectoryBuilder().build()


def test_sensor_lowpass_is_minus_3db_at_cutoff_and_noise_levels():
    cfg = SensorConfig(lowpass_hz=20.0)
    dt = 1 / 400
    a = cfg.lowpass_alpha(dt)
    z = np.exp(1j * 2 * np.pi * 20.0 * dt)
    gain = abs(a / (1 - (1 - a) / z))          # y_k = y_{k-1} + a (x_k - y_{k-1})
    assert abs(20 * np.log10(gain) + 3.0) < 0.2
    n = np.random.default_rng(0).standard_normal((12, 20000))
    z3 = tuple(jnp.zeros(20000) for _ in range(3))
    obs, _ = sense(cfg, dt, z3, z3, z3, z3, z3, noise=tuple(jnp.asarray(r) for r in n))
    np.testing.assert_allclose(np.std(np.asarray(obs.euler), axis=1), math.radians(0.1), rtol=0.05)
    np.testing.assert_allclose(np.std(np.asarray(obs.pos), axis=1), 0.1, rtol=0.05)
    with pytest.raises(QFTInputError):
        SensorConfig.from_dict({"lowpass_hz": 0.0})


def test_hanging_mass_timeline_and_torque_in_gimbal():
    d = hanging_mass(0.1, 0.63, rotor=3, release_s=2.0, hang_s=1.0, removal_s=1.0)
    g = 9.80665
    t_ff = math.sqrt(2 * 0.63 / g)
    assert math.isclose(t_ff, 0.358, abs_tol=1e-3)
    t = np.arange(0, 6, 1e-4)
    f = np.asarray(jax.vmap(d.hanging_force)(jnp.asarray(t)))
    assert np.all(f[t < 2.0 + t_ff - 1e-3] == 0)
    impulse = np.sum(f[(t >= 2 + t_ff - 1e-3) & (t < 2 + t_ff + 0.05)]) * 1e-4 - 0.1 * g * 0.05
    assert math.isclose(impulse, 0.1 * math.sqrt(2 * g * 0.63), rel_tol=0.02)   # snatch m v
    hang = f[(t > 2 + t_ff + 0.1) & (t < 2 + t_ff + 0.9)]
    np.testing.assert_allclose(hang, 0.1 * g)
    assert np.all(f[t > 2 + t_ff + 2.0 + 1e-3] == 0)                            # removed by ramp
    p = make_params(dtype=jnp.float64)
    x = hover_state(p, dtype=jnp.float64)
    fw, tb, pfw, pb = d.terms(2.0 + t_ff + 0.5)
    dx = derivative(p, x, x.rotor, Env((0.0,) * 3, fw, tb, pfw, pb), gimbal=True)
    # rear rotor pulled down: static torque m g l, nose up (negative pitch acceleration)
    assert math.isclose(float(dx.omega[1]), -0.1 * g * 0.25 / float(p.iyy), rel_tol=1e-12)
    assert abs(float(dx.omega[0])) < 1e-15 and float(dx.vel[2]) == 0.0
    dx = derivative(p, x, x.rotor, Env((0.0,) * 3, fw, tb, pfw, pb), gimbal=False)
    assert math.isclose(float(dx.vel[2]), -0.1 * g / float(p.mass), rel_tol=1e-12)
    with pytest.raises(QFTInputError):
        hanging_mass(rotor=5)
