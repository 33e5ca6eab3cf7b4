"""AC_WPNav's track_dt_scalar (advance_wp_target_along_track): the S-curve clock of the ArduCopter
stack slows when the vehicle lags. The controller's rate against a hand-written copy of the
firmware's formula, inv_sqrt_controller against its definition (sqrt_controller's inverse), the
table read at a fractional clock against numpy.interp, and the closed loop: a constant reference
gives exactly the results without the clock, a lagging vehicle slows it."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.controllers import arducopter as ac
from sims.controllers.base import Observation
from sims.controllers.discrete import inv_sqrt_controller, sqrt_controller
from sims.environment.wind import WindConfig, make_wind_cases
from sims.rollout import ControllerStack, SimConfig, reference_at, reference_table, simulate
from sims.scurve import plan_waypoints
from sims.trajectory import constant_reference
from sims.vehicle.params import VehicleConfig

DT = 1.0 / 400.0


@pytest.mark.parametrize("p,d", [(1.0, 2.5), (0.5, 1.0), (3.0, 0.2)])
def test_inv_sqrt_controller_inverts_sqrt_controller(p, d):
    """sqrt_controller(inv_sqrt_controller(v)) = v on both branches (AP_Math/control.cpp)."""
    v = np.linspace(-12.0, 12.0, 97)
    e = inv_sqrt_controller(jnp.asarray(v), p, d)
    np.testing.assert_allclose(np.asarray(sqrt_controller(e, p, d, None)), v, rtol=1e-12, atol=1e-12)


def test_inv_sqrt_controller_degenerate_branches():
    """p = 0: v²/(2D); D <= 0: v/p; both zero: 0; the NE error limit of the defaults
    (10 m/s, P 1, 2.5 m/s²) is 2.5/2 + 100/5 = 21.25 m."""
    assert float(inv_sqrt_controller(3.0, 0.0, 2.0)) == pytest.approx(9.0 / 4.0, rel=1e-15)
    assert float(inv_sqrt_controller(-3.0, 2.0, 0.0)) == pytest.approx(-1.5, rel=1e-15)
    assert float(inv_sqrt_controller(3.0, 0.0, 0.0)) == 0.0
    assert float(inv_sqrt_controller(10.0, 1.0, 2.5)) == pytest.approx(21.25, rel=1e-15)


def _ref_rate(s_prev, vel_des, err, vel_est, kp, accel_cmss, jerk, dt=DT):
    """advance_wp_target_along_track's _track_dt_scalar update, transcribed (plain floats)."""
    raw = 1.0
    n2 = sum(v * v for v in vel_des)
    if n2 > 0:
        n = math.sqrt(n2)
        d = [v / n for v in vel_des]
        track_err = sum(e * di for e, di in zip(err, d))
        track_vel = sum(v * di for v, di in zip(vel_est, d))
        raw = min(max(0.05 + (track_vel - kp * track_err) / n, 0.0), 1.0)
    tc = 0.01 * accel_cmss / jerk if jerk != 0 else 1.0
    return s_prev + (raw - s_prev) * (dt / tc)


def _obs(vel):
    z = jnp.zeros(3)
    return Observation(z, jnp.asarray(vel), z, z, z)


def test_path_clock_rate_matches_the_firmware_formula():
    pc = ac.ArduPositionController.make()
    P = jax.tree_util.tree_map(float, pc.params)
    rng = np.random.default_rng(4)
    for _ in range(40):
        s0 = float(rng.uniform(0.0, 1.0))
        vd = rng.normal(size=3) * rng.choice([0.0, 2.0])
        err = rng.normal(size=3) * 2.0
        ve = rng.normal(size=3) * 2.0
        st = pc.init()
        st = ac.ArduPositionState(**{**st.__dict__, "track_scalar": jnp.asarray(s0),
                                     "vel_desired": jnp.asarray(vd), "track_err": jnp.asarray(err)})
        rate, new = pc.path_clock_rate(st, _obs(ve), DT)
        want = _ref_rate(s0, vd, err, ve, P.PSC_POSXY_P, P.WPNAV_ACCEL, P.WPNAV_JERK)
        assert float(rate) == pytest.approx(want, rel=1e-12, abs=1e-14)
        assert float(new.track_scalar) == float(rate)


def test_path_clock_time_constant_is_accel_over_jerk():
    """A vehicle at rest behind a moving target: raw = 0 (clamped), so the rate decays from 1 as
    (1 - dt/tc)^n with tc = WPNAV_ACCEL/WPNAV_JERK = 2.5 s."""
    pc = ac.ArduPositionController.make()
    st = pc.init()
    st = ac.ArduPositionState(**{**st.__dict__, "vel_desired": jnp.asarray([5.0, 0.0, 0.0]),
                                 "track_err": jnp.asarray([3.0, 0.0, 0.0])})
    for _ in range(400):
        _, st = pc.path_clock_rate(st, _obs([0.0, 0.0, 0.0]), DT)
    assert float(st.track_scalar) == pytest.approx((1 - DT / 2.5) ** 400, rel=1e-10)
    assert float(st.track_scalar) == pytest.approx(math.exp(-1.0 / 2.5), rel=2e-3)


def test_position_step_stores_limited_error_and_reference_velocity():
    """The next tick's rate reads the P controllers' limited error (AC_P_2D: length <=
    inv_sqrt_controller(WPNAV_SPEED, PSC_POSXY_P, WPNAV_ACCEL) = 21.25 m; AC_P_1D: within
    [inv_sqrt(-WPNAV_SPEED_DN), inv_sqrt(WPNAV_SPEED_UP)]) and the reference velocity."""
    from tests.test_arducopter_firmware import _pos_obs, _ref_at
    pc = ac.ArduPositionController.make()
    _, st = pc.step(pc.init(), _pos_obs(pos=(0.0, 0.0, 5.0)),
                    _ref_at(pos=(30.0, 40.0, 25.0), vel=(1.0, 2.0, 0.5)), DT)
    np.testing.assert_allclose(np.asarray(st.track_err[:2]), np.array([30.0, 40.0]) / 50.0 * 21.25,
                               rtol=1e-12)
    up = float(inv_sqrt_controller(2.5, 1.0, 1.0))
    assert float(st.track_err[2]) == pytest.approx(up, rel=1e-12)
    np.testing.assert_allclose(np.asarray(st.vel_desired), [1.0, 2.0, 0.5])


def test_reference_at_interpolates_rows():
    cfg = SimConfig(duration_s=0.05, dtype="float64")
    tr = plan_waypoints((0.0, 0.0, 5.0), [(3.0, 0.0, 5.0)], 2.0, 2.5, dtype=jnp.float64)
    tab = reference_table(tr, cfg)
    pos = np.asarray(tab.pos)
    for tau in (0.0, 3.0, 7.25, 11.9, float(pos.shape[0] - 1), 1e9):
        got = np.asarray(reference_at(tab, jnp.asarray(tau)).pos)
        rows = np.arange(pos.shape[0])
        want = [np.interp(tau, rows, pos[:, i]) for i in range(3)]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
    assert np.array_equal(np.asarray(reference_at(tab, jnp.asarray(4.0)).pos), pos[4])


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class _NoClock(ac.ArduPositionController):
    """The ArduCopter position controller with the S-curve clock left at real time."""

    advances_path_clock: ClassVar[bool] = False


FLIGHT_S = 4.0     # one flight length for both closed-loop tests: two compiled programs in all


def _fly(pos_ctrl, att_ctrl, ref, duration):
    cfg = SimConfig(duration_s=duration, dtype="float64", record_every=4, sensor_noise=False,
                    turbulence=False)
    p = VehicleConfig().sample_params(2, seed=0, dtype=jnp.float64)
    w = make_wind_cases(WindConfig(turbulence="none", mean_speed_kmh=10.0), 2, cfg.dt_att,
                        seed=1, dtype=jnp.float64)
    return simulate(p, w, ControllerStack(pos_ctrl, att_ctrl), ref, None, cfg, key=jax.random.key(0))


def _no_clock(pc):
    return _NoClock(**{f: getattr(pc, f) for f in ("params", "thr_hover", "thrust_max_n",
                                                   "throttle_cutoff_hz")})


def test_constant_reference_flies_exactly_as_without_the_clock():
    """A reference at rest: the rate stays 1 and the clock reads integer rows, so the reference
    is the same table row and the flight the same to rounding (two XLA programs: 1e-12 relative)."""
    pc, att = ac.from_config()
    ref = constant_reference((0.0, 0.0, 5.0), dtype=jnp.float64)
    a, b = _fly(pc, att, ref, FLIGHT_S), _fly(_no_clock(pc), att, ref, FLIGHT_S)
    np.testing.assert_array_equal(np.asarray(a.series["ref_pos"]), np.asarray(b.series["ref_pos"]))
    for k in ("pos", "euler"):
        np.testing.assert_allclose(np.asarray(a.series[k]), np.asarray(b.series[k]), rtol=1e-12,
                                   atol=1e-15)
    np.testing.assert_allclose(np.asarray(a.metrics["pos_mae_m"]), np.asarray(b.metrics["pos_mae_m"]),
                               rtol=1e-12)


def test_lagging_vehicle_slows_the_clock():
    """A 20 m leg at 10 m/s from rest (the first 4 s): the vehicle lags the S-curve, so the firmware's reference
    runs behind the planned one: the recorded reference is the plan at an earlier time, never
    ahead, and moves forward monotonically."""
    pc, att = ac.from_config()
    tr = plan_waypoints((0.0, 0.0, 5.0), [(20.0, 0.0, 5.0)], 10.0, 2.5, dtype=jnp.float64)
    a, b = _fly(pc, att, tr, FLIGHT_S), _fly(_no_clock(pc), att, tr, FLIGHT_S)
    ra, rb = np.asarray(a.series["ref_pos"])[..., 0], np.asarray(b.series["ref_pos"])[..., 0]
    assert np.all(ra <= rb + 1e-12)
    assert np.max(rb - ra) > 0.05
    assert np.all(np.diff(ra, axis=1) >= -1e-12)            # the clock never runs backwards
