"""The IMU's two-pole filters (ArduPilot LowPassFilter2p) against scipy's Butterworth design, and
the loop rates of the rollout: a position controller that runs every attitude tick (ArduCopter's
AC_PosControl in the 400 Hz fast loop) is stepped 4 times per estimator tick with dt = 1/400 s."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from sims.controllers.base import AttitudeSetpoint
from sims.controllers.simple_pid import PIDAttitude
from sims.environment.wind import WindConfig, make_wind_cases
from sims.navigation import NavigationConfig
from sims.rollout import ControllerStack, SimConfig, simulate
from sims.sensors import lowpass2p_coeffs, lowpass2p_reset, lowpass2p_step
from sims.trajectory import constant_reference
from sims.vehicle.params import VehicleConfig


@pytest.mark.parametrize("fs,fc", [(400.0, 20.0), (400.0, 5.0), (1000.0, 20.0), (400.0, 188.0)])
def test_lowpass2p_is_the_prewarped_butterworth(fs, fc):
    """Coefficients equal scipy.signal.butter(2, fc, fs=fs) (cutoff clamped to 0.4 fs as
    compute_params does); -3 dB at the cutoff."""
    b0, b1, b2, a1, a2 = lowpass2p_coeffs(fs, fc)
    b, a = scipy.signal.butter(2, min(fc, 0.4 * fs), fs=fs)
    np.testing.assert_allclose([b0, b1, b2], b, rtol=1e-12)
    np.testing.assert_allclose([1.0, a1, a2], a, rtol=1e-12, atol=1e-15)
    _, h = scipy.signal.freqz([b0, b1, b2], [1.0, a1, a2], worN=[min(fc, 0.4 * fs)], fs=fs)
    assert abs(20 * np.log10(abs(h[0])) + 3.0103) < 1e-3
    assert lowpass2p_coeffs(fs, 0.0) is None


def test_lowpass2p_step_matches_lfilter_from_a_reset_value():
    """Direct form II from the reset state (output = the first sample) equals scipy's lfilter
    started in steady state at that value; a pass-through filter returns its input."""
    c = lowpass2p_coeffs(400.0, 20.0)
    rng = np.random.default_rng(0)
    x = 0.3 + rng.normal(size=200)
    d = lowpass2p_reset(jnp.asarray(x[0]), c)
    ys = []
    for v in x:
        y, d = lowpass2p_step(jnp.asarray(v), d, c)
        ys.append(float(y))
    b, a = scipy.signal.butter(2, 20.0, fs=400.0)
    ref, _ = scipy.signal.lfilter(b, a, x, zi=scipy.signal.lfilter_zi(b, a) * x[0])
    np.testing.assert_allclose(ys, ref, rtol=1e-10, atol=1e-12)
    y, d2 = lowpass2p_step(jnp.asarray(2.0), (0.0, 0.0), None)
    assert float(y) == 2.0 and d2 == (0.0, 0.0)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class _CountingPosition:
    """Hover setpoint whose pitch carries (number of steps, summed dt) so the test can read them
    from the recorded setpoint: pitch = 1e-6 * steps, roll = 1e-6 * sum(dt) / 0.0025."""

    every: ClassVar[bool] = False

    def init(self):
        return (jnp.zeros(()), jnp.zeros(()))

    def step(self, state, obs, ref, dt):
        n, t = state[0] + 1.0, state[1] + dt
        sp = AttitudeSetpoint(roll=1e-6 * t / 0.0025, pitch=1e-6 * n, yaw_rate=jnp.zeros(()),
                              thrust=jnp.asarray(1.5 * 9.80665))
        return sp, (n, t)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class _CountingEveryTick(_CountingPosition):
    runs_every_attitude_tick: ClassVar[bool] = True


@pytest.mark.parametrize("nav", [None, NavigationConfig(enabled=True)])
def test_position_controller_rate(nav):
    cfg = SimConfig(duration_s=0.1, dtype="float64", record_every=1, sensor_noise=False, turbulence=False)
    p = VehicleConfig().sample_params(1, seed=0, dtype=jnp.float64)
    w = make_wind_cases(WindConfig(turbulence="none"), 1, cfg.dt_att, seed=1, dtype=jnp.float64)
    ref = constant_reference((0.0, 0.0, 5.0), dtype=jnp.float64)
    for ctrl, per_tick in ((_CountingPosition(), 1), (_CountingEveryTick(), cfg.ratio)):
        r = simulate(p, w, ControllerStack(ctrl, PIDAttitude()), ref, None, cfg, key=jax.random.key(0),
                     navigation=nav)
        sp = np.asarray(r.series["sp"])[0]                      # (n_pos, 4), after each tick's last step
        steps = np.rint(sp[:, 1] / 1e-6)
        np.testing.assert_array_equal(steps, per_tick * np.arange(1, cfg.n_pos + 1))
        dt_sum = sp[:, 0] / 1e-6 * 0.0025
        np.testing.assert_allclose(dt_sum, np.arange(1, cfg.n_pos + 1) * cfg.dt_att * cfg.ratio, rtol=1e-9)
