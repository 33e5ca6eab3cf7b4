"""The ``[navigation]`` section (:class:`NavigationConfig`), without JAX; the estimator is
:mod:`sims.navigation` (which re-exports it)."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

from qftjax.errors import finite_number, require

if TYPE_CHECKING:
    from sims.navigation import NavigationModel


MAX_VALUE = {"tau": 1e9, "other": 1e6}    # largest accepted value: time constants (s), the rest


@dataclass(frozen=True)
class NavigationConfig:
    """[navigation] section. SI units; noise values are 1σ per axis.

    enabled               false  fly both stacks' position loops on the estimate (code default
                                 off so configs without the section keep their numbers;
                                 sims/configs/paper.toml sets true)
    rate_hz               100    estimator rate = position-controller rate [PAPER rate]
    gps_rate_hz           5      GPS update rate (ArduPilot GPS_RATE_MS 200) [RECON]
    gps_h_noise_m         0.3    GPS horizontal white position noise [RECON]
    gps_v_noise_m         0.5    GPS vertical white position noise [RECON]
    gps_vel_noise_m_s     0.1    GPS (Doppler) velocity white noise [RECON]
    gps_bias_h_m          0.5    GPS horizontal bias, stationary σ [RECON]
    gps_bias_v_m          1.0    GPS vertical bias, stationary σ [RECON]
    gps_bias_tau_s        60     GPS bias correlation time [RECON]
    baro_rate_hz          20     barometer update rate [RECON]
    baro_noise_m          0.1    barometer white altitude noise [RECON]
    baro_bias_m           0.3    barometer bias (drift), stationary σ [RECON]
    baro_bias_tau_s       300    barometer bias correlation time [RECON]
    accel_noise_m_s2      0.05   accelerometer white noise per estimator sample [RECON]
    accel_bias_m_s2       0.05   accelerometer bias, stationary σ [RECON]
    accel_bias_tau_s      300    accelerometer bias correlation time [RECON]
    init_pos_sigma_m      1.0    initial filter position σ [RECON]
    init_vel_sigma_m_s    0.5    initial filter velocity σ [RECON]

    The filter's noise model uses the same σ (a matched filter), except that it treats GPS
    position error as white with variance σ_white² + σ_bias² (the bias is not a state).
    """

    enabled: bool = False
    rate_hz: float = 100.0
    gps_rate_hz: float = 5.0
    gps_h_noise_m: float = 0.3
    gps_v_noise_m: float = 0.5
    gps_vel_noise_m_s: float = 0.1
    gps_bias_h_m: float = 0.5
    gps_bias_v_m: float = 1.0
    gps_bias_tau_s: float = 60.0
    baro_rate_hz: float = 20.0
    baro_noise_m: float = 0.1
    baro_bias_m: float = 0.3
    baro_bias_tau_s: float = 300.0
    accel_noise_m_s2: float = 0.05
    accel_bias_m_s2: float = 0.05
    accel_bias_tau_s: float = 300.0
    init_pos_sigma_m: float = 1.0
    init_vel_sigma_m_s: float = 0.5

    @classmethod
    def from_dict(cls, d: dict | None) -> "NavigationConfig":
        d = dict(d or {})
        names = {f.name for f in fields(cls)}
        for k, v in d.items():
            require(k in names, f"navigation.{k}", v, f"one of {sorted(names)}")
        return cls(**d).validate()

    def validate(self) -> "NavigationConfig":
        positive = {"rate_hz", "gps_rate_hz", "baro_rate_hz", "gps_bias_tau_s", "baro_bias_tau_s",
                    "accel_bias_tau_s", "init_pos_sigma_m", "init_vel_sigma_m_s"}
        require(isinstance(self.enabled, bool), "navigation.enabled", self.enabled, "true or false")
        for f in fields(self):
            if f.name == "enabled":
                continue
            v = getattr(self, f.name)
            ok = finite_number(v)
            strict = f.name in positive
            top = MAX_VALUE["tau" if f.name.endswith("_tau_s") else "other"]
            require(ok and (v > 0 if strict else v >= 0) and v <= top, f"navigation.{f.name}", v,
                    f"a finite number {'> 0' if strict else '>= 0'} and <= {top:g} (the filter squares "
                    "noises and sigmas: their squares must stay finite in float32)")
        for k in ("gps_rate_hz", "baro_rate_hz"):
            r = self.rate_hz / getattr(self, k)
            require(math.isfinite(r) and abs(r - round(r)) < 1e-9 and round(r) >= 1, f"navigation.{k}",
                    getattr(self, k), f"a divisor of navigation.rate_hz = {self.rate_hz}")
        require(self.gps_h_noise_m ** 2 + self.gps_bias_h_m ** 2 > 0, "navigation.gps_h_noise_m",
                self.gps_h_noise_m, "> 0 (or gps_bias_h_m > 0): the filter needs R > 0")
        require(self.gps_v_noise_m ** 2 + self.gps_bias_v_m ** 2 > 0, "navigation.gps_v_noise_m",
                self.gps_v_noise_m, "> 0 (or gps_bias_v_m > 0): the filter needs R > 0")
        require(self.gps_vel_noise_m_s > 0, "navigation.gps_vel_noise_m_s", self.gps_vel_noise_m_s,
                "> 0 (the filter needs R > 0)")
        require(self.baro_noise_m ** 2 + self.baro_bias_m ** 2 > 0, "navigation.baro_noise_m",
                self.baro_noise_m, "> 0 (or baro_bias_m > 0): the filter needs R > 0")
        return self

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def build(self, dtype=None) -> "NavigationModel":
        """The numeric model (pytree of scalars, differentiable) with static update periods
        (``dtype`` None: float64)."""
        import jax.numpy as jnp

        from sims.navigation import NavigationModel
        dtype = jnp.float64 if dtype is None else dtype
        f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        names = [fl.name for fl in fields(self) if fl.name not in ("enabled", "rate_hz",
                                                                   "gps_rate_hz", "baro_rate_hz")]
        return NavigationModel(**{k: f(getattr(self, k)) for k in names}, dt=self.dt,
                               gps_every=int(round(self.rate_hz / self.gps_rate_hz)),
                               baro_every=int(round(self.rate_hz / self.baro_rate_hz)))


__all__ = ["NavigationConfig"]
