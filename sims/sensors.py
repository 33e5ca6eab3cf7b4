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
from dataclasses import dataclass

import jax.numpy as jnp

from qftjax.errors import require
from sims.controllers.base import Observation


@dataclass(frozen=True)
class SensorConfig:
    """[sensors] section. Noise standard deviations per axis (scalars broadcast to 3 axes)."""

    euler_noise_deg: float = 0.1       # [RECON]
    rate_noise_rad_s: float = 0.01     # [RECON]
    pos_noise_m: float = 0.1           # [RECON]
    vel_noise_m_s: float = 0.05        # [RECON]
    lowpass_hz: float = 20.0           # [PAPER] 20 Hz filter before the derivatives
    gyro_filter_hz: float = 20.0       # INS_GYRO_FILTER (0 = off)
    accel_filter_hz: float = 20.0      # INS_ACCEL_FILTER (0 = off)

    @classmethod
    def from_dict(cls, d: dict | None) -> "SensorConfig":
        from qftjax.config.schema import check_keys
        d = dict(check_keys({} if d is None else d, cls.__dataclass_fields__, "sensors"))
        cfg = cls(**d)
        cfg.validate()
        return cfg

    def validate(self):
        for k in self.__dataclass_fields__:
            v = getattr(self, k)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            ok = ok and (v > 0 if k == "lowpass_hz" else v >= 0)
            require(ok, f"sensors.{k}", v, "a finite number " + ("> 0" if k == "lowpass_hz" else ">= 0")
                    + (" (0 = off)" if k.endswith("_filter_hz") else ""))

    @property
    def noisy(self) -> bool:
        return any(getattr(self, k) > 0 for k in ("euler_noise_deg", "rate_noise_rad_s",
                                                   "pos_noise_m", "vel_noise_m_s"))

    def sigmas(self):
        """(12,) noise standard deviations in SI, order euler, rates, pos, vel."""
        return [math.radians(self.euler_noise_deg)] * 3 + [self.rate_noise_rad_s] * 3 + \
            [self.pos_noise_m] * 3 + [self.vel_noise_m_s] * 3

    def lowpass_alpha(self, dt: float) -> float:
        """Exact discretisation of 1/(tau s + 1): y += alpha (x - y), alpha = 1 - exp(-2 pi f dt)."""
        return 1.0 - math.exp(-2 * math.pi * self.lowpass_hz * dt)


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
