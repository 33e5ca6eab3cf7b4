"""Sensor model: additive Gaussian noise on attitude, rates, position, velocity, a first-order
low-pass (20 Hz default [PAPER]: the paper filters the Euler-angle errors before differentiating)
on the Euler angles that feed derivative action, and the IMU's two-pole low-pass filters.

IMU filters (ArduPilot ``AP_InertialSensor``): the gyro rates every controller reads pass through
``LowPassFilter2p`` at ``INS_GYRO_FILTER`` (20 Hz default), the accelerometer at
``INS_ACCEL_FILTER`` (20 Hz): a second-order Butterworth by the bilinear transform with prewarp
(``DigitalBiquadFilter::compute_params``, cutoff clamped to 0.4 × the sample rate), direct form II,
reset to the first sample. Here it runs at the attitude-loop rate; the firmware runs it at the
sensor's own sample rate (≥ 1 kHz on most boards). The attitude estimate is not filtered: the
EKF integrates the raw delta angles and delta velocities.

Noise levels are [RECON] defaults (not from the paper).
"""
from __future__ import annotations

import math

import jax.numpy as jnp

from sims.controllers.base import Observation
from sims.sensor_config import SensorConfig  # the [sensors] section (no JAX)


def lowpass2p_coeffs(sample_hz: float, cutoff_hz: float):
    """(b0, b1, b2, a1, a2) of ArduPilot's ``LowPassFilter2p`` (``DigitalBiquadFilter::
    compute_params``), or None for a pass-through (cutoff 0)."""
    fc = min(cutoff_hz, 0.4 * sample_hz)
    if not fc > 0:
        return None
    ohm = math.tan(math.pi * fc / sample_hz)
    c = 1.0 + 2.0 * math.cos(math.pi / 4) * ohm + ohm * ohm
    b0 = ohm * ohm / c
    return (b0, 2.0 * b0, b0, 2.0 * (ohm * ohm - 1.0) / c, (1.0 - 2.0 * math.cos(math.pi / 4) * ohm + ohm * ohm) / c)


def lowpass2p_reset(value, coeffs):
    """Delay elements (d1, d2) of a filter reset to ``value`` (its output is then ``value``)."""
    if coeffs is None:
        return (value * 0.0, value * 0.0)
    _, _, _, a1, a2 = coeffs
    d = value * (1.0 / (1.0 + a1 + a2))
    return (d, d)


def lowpass2p_step(x, delay, coeffs):
    """One sample of ``DigitalBiquadFilter::apply`` (direct form II): (output, new delays)."""
    if coeffs is None:
        return x, delay
    b0, b1, b2, a1, a2 = coeffs
    d1, d2 = delay
    d0 = x - d1 * a1 - d2 * a2
    return d0 * b0 + d1 * b1 + d2 * b2, (d0, d1)


def _wrap(a):
    """Angle wrapped to [-pi, pi] (no transcendental calls: this runs at every 400 Hz tick)."""
    return a - (2 * math.pi) * jnp.round(a * (1 / (2 * math.pi)))


def sense(cfg: SensorConfig, dt: float, pos, vel, euler, rates, filt, noise=None):
    """Observation and the new filter state (3-tuple). ``noise``: None, 12 standard normals
    (euler, rates, pos, vel) or 6 (euler, rates only: pos and vel are passed through unchanged).

    The low-pass runs on the (noisy) Euler angles; the yaw difference is wrapped to [-pi, pi].
    """
    if noise is not None and cfg.noisy:
        s = cfg.sigmas()
        euler = tuple(euler[i] + s[i] * noise[i] for i in range(3))
        rates = tuple(rates[i] + s[3 + i] * noise[3 + i] for i in range(3))
        if len(noise) > 6:
            pos = tuple(pos[i] + s[6 + i] * noise[6 + i] for i in range(3))
            vel = tuple(vel[i] + s[9 + i] * noise[9 + i] for i in range(3))
    a = cfg.lowpass_alpha(dt)
    filt = tuple(filt[i] + a * (_wrap(euler[i] - filt[i]) if i == 2 else euler[i] - filt[i])
                 for i in range(3))
    obs = Observation(pos=jnp.stack(pos), vel=jnp.stack(vel), euler=jnp.stack(euler),
                      rates=jnp.stack(rates), euler_filt=jnp.stack(filt))
    return obs, filt
