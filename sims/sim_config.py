"""The ``[sim]`` section (:class:`SimConfig`: rates, substeps, duration, limits, chunking), parsed
and validated without JAX; the simulator is :mod:`sims.rollout` (which re-exports it)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from qftjax.config.schema import MAX_INTEGER
from qftjax.errors import finite_number, require

INTEGRATORS = ("rk4", "rk2", "euler")     # sims.vehicle.integrators.STEPS (checked there)


@dataclass(frozen=True)
class SimConfig:
    """[sim] section (static structure of a rollout). Defaults: 400 Hz attitude, 100 Hz position,
    4 RK4 substeps per attitude tick [PAPER rates; RECON limits]."""

    att_rate_hz: float = 400.0
    pos_rate_hz: float = 100.0
    substeps: int = 4
    integrator: str = "rk4"            # plant integrator over a substep: "rk4" | "rk2" | "euler"
    duration_s: float = 10.0
    dtype: str = "float32"
    mode: str = "free"                 # "free" | "gimbal"
    gimbal_friction: float = 0.002     # N m s/rad [RECON]
    max_tilt_deg: float = 75.0         # attitude divergence limit
    max_pos_err_m: float = 25.0        # position divergence limit (free mode)
    max_sat_fraction: float = 0.2      # rotor saturated in more than this fraction of ticks
    turbulence: bool = True            # run the Dryden filters (False: mean wind/gusts/series only)
    sensor_noise: bool = True
    record_every: int = 0              # record a time series every k position ticks (0 = off)
    remat_segment_s: float = 0.0       # jax.checkpoint segment length (0 = one segment)
    remat_tick: bool = True            # jax.checkpoint each position tick (gradients only)
    chunk_size: int = 4096
    unroll: bool = False               # unroll substeps and attitude ticks (slow compile; measured
                                       # slower than the rolled loops in this version)
    workers: int = 0                   # concurrent shards on the CPU (0 = one per core, 1 = serial)

    @classmethod
    def from_dict(cls, d: dict | None) -> "SimConfig":
        from qftjax.config.schema import check_keys
        d = dict(check_keys({} if d is None else d, cls.__dataclass_fields__, "sim"))
        cfg = cls(**d)
        cfg.validate()
        return cfg

    def validate(self) -> "SimConfig":
        def num(k, lo=0.0, strict=True):
            v = getattr(self, k)
            ok = finite_number(v)
            require(ok and (v > lo if strict else v >= lo), f"sim.{k}", v,
                    f"a finite number {'>' if strict else '>='} {lo}")
        for k in ("att_rate_hz", "pos_rate_hz", "duration_s", "max_tilt_deg", "max_pos_err_m"):
            num(k)
        for k in ("gimbal_friction", "max_sat_fraction", "remat_segment_s"):
            num(k, strict=False)
        for k in ("substeps", "chunk_size", "record_every", "workers"):
            v = getattr(self, k)
            lo = 0 if k in ("record_every", "workers") else 1
            require(isinstance(v, int) and not isinstance(v, bool) and v >= lo,
                    f"sim.{k}", v, f"an integer >= {lo}")
            require(v <= MAX_INTEGER, f"sim.{k}", v, f"an integer of at most 2**53 = {MAX_INTEGER}")
        for k in ("turbulence", "sensor_noise", "remat_tick", "unroll"):
            require(isinstance(getattr(self, k), bool), f"sim.{k}", getattr(self, k), "true or false")
        r = self.att_rate_hz / self.pos_rate_hz
        require(math.isfinite(r) and abs(r - round(r)) < 1e-9 and round(r) >= 1, "sim.pos_rate_hz", self.pos_rate_hz,
                f"a divisor of the attitude rate ([loop] rate_hz = {self.att_rate_hz:g} Hz; integer ratio)")
        n = self.duration_s * self.pos_rate_hz
        require(abs(n - round(n)) < 1e-6 and round(n) >= 1, "sim.duration_s", self.duration_s,
                "a whole number of position periods")
        if self.remat_segment_s > 0:
            s = self.remat_segment_s * self.pos_rate_hz
            require(abs(s - round(s)) < 1e-6 and round(s) >= 1 and round(n) % round(s) == 0, "sim.remat_segment_s",
                    self.remat_segment_s, "a whole number of position periods dividing duration_s")
        require(self.dtype in ("float32", "float64"), "sim.dtype", self.dtype, '"float32" or "float64"')
        require(self.mode in ("free", "gimbal"), "sim.mode", self.mode, '"free" or "gimbal"')
        require(isinstance(self.integrator, str) and self.integrator in INTEGRATORS, "sim.integrator",
                self.integrator, " or ".join(f'"{n}"' for n in INTEGRATORS))
        require(self.max_tilt_deg <= 180, "sim.max_tilt_deg", self.max_tilt_deg, "<= 180")
        return self

    @property
    def ratio(self) -> int:
        return int(round(self.att_rate_hz / self.pos_rate_hz))

    @property
    def dt_att(self) -> float:
        return 1.0 / self.att_rate_hz

    @property
    def n_pos(self) -> int:
        return int(round(self.duration_s * self.pos_rate_hz))

    @property
    def seg_len(self) -> int:
        return int(round(self.remat_segment_s * self.pos_rate_hz)) if self.remat_segment_s > 0 else self.n_pos

    @property
    def jdtype(self):
        import jax.numpy as jnp
        return jnp.float32 if self.dtype == "float32" else jnp.float64


__all__ = ["INTEGRATORS", "SimConfig"]
