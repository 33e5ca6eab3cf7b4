"""The ``[sensors]`` section (:class:`SensorConfig`: noise levels, the Euler low-pass, the IMU
filters' cut-offs), without JAX; the sensor model is :mod:`sims.sensors` (which re-exports it)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from qftjax.errors import finite_number, require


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
            ok = finite_number(v)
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


__all__ = ["SensorConfig"]
