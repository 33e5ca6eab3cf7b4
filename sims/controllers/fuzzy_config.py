"""The ``[fuzzy]`` section (:class:`FuzzyPositionConfig`, one :class:`FuzzyAxisConfig` per axis),
parsed and validated without JAX; ``build`` makes the JAX controller
(:class:`sims.controllers.fuzzy_position.FuzzyPositionController`, whose module re-exports these
classes). Defaults are the reconstruction [RECON] of sims/configs/reconstruction.md (see
:mod:`sims.controllers.fuzzy_position`)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from qftjax.errors import finite_number, require
from qftjax.fuzzy_rules import DEFUZZ_METHODS, N_LABELS, recon_rules, validate_breakpoints, validate_rules
from sims.environment.wind_config import WindConfig
from sims.vehicle.vehicle_config import GRAVITY, VehicleConfig

if TYPE_CHECKING:
    from qftjax.fuzzy import FuzzyController
    from sims.controllers.fuzzy_position import FuzzyPositionController

_EVEN = (-1.0, -0.5, 0.0, 0.5, 1.0)

# [RECON] safety factor of the x/y integral clamp over the steady lean of the worst mean wind
# (derivation: sims/configs/reconstruction.md 4.6): it covers the slow part of the Dryden
# turbulence (σ_u = 1.5 m/s, correlation time L_u/V ≈ 7 s, slower than the integral) and the
# drag of the 1.5 m/s mission legs flown into that wind on top of the mean wind.
INTEGRAL_LIMIT_SAFETY = 2.0


def wind_lean_deg(speed_m_s: float, drag_lin: float, drag_quad: float, mass_kg: float) -> float:
    """Steady lean (deg) that holds position against a horizontal airspeed: the tilted thrust's
    horizontal part balances the body drag, tan θ = (c_l·v + c_q·v²)/(m·g)."""
    v = float(speed_m_s)
    # a zero coefficient contributes nothing even where v² overflows (0·inf would be NaN)
    drag = sum(c * x for c, x in ((drag_lin, v), (drag_quad, v * v)) if c != 0.0)
    return math.degrees(math.atan(drag / (mass_kg * GRAVITY)))   # ≤ 90° for any finite input


def wind_integral_limit_deg(vehicle: VehicleConfig | None = None, wind: WindConfig | None = None,
                            safety: float = INTEGRAL_LIMIT_SAFETY) -> float:
    """[RECON] default x/y ``integral_limit`` (deg): ``safety`` × the steady lean of the worst
    mean wind of ``[wind]`` (mean_speed_kmh + mean_speed_spread_kmh) on the lightest, most draggy
    vehicle of the ``[vehicle]`` box (ends of the mass / drag_lin_xy / drag_quad_xy ranges).
    Code defaults (None): 2 × 6.16° = 12.3° (20 km/h, 1.4 kg, 0.10 N·s/m, 0.03 N·s²/m²)."""
    vehicle = VehicleConfig() if vehicle is None else vehicle
    wind = WindConfig() if wind is None else wind

    def end(k, pick):
        nom, rng = vehicle.box[k]
        return float(pick(rng)) if rng is not None else float(nom)
    v = (wind.mean_speed_kmh + wind.mean_speed_spread_kmh) / 3.6
    return safety * wind_lean_deg(v, end("drag_lin_xy", max), end("drag_quad_xy", max), end("mass", min))


DEFAULT_XY_INTEGRAL_LIMIT_DEG = wind_integral_limit_deg()   # 12.33° of the code-default vehicle and wind


@dataclass(frozen=True)
class FuzzyAxisConfig:
    """One axis. Ranges are physical; breakpoints normalised (inputs: ±1 = ±range)."""

    error_range_m: float = 4.0                 # [RECON] error universe ±, m
    rate_range_m_s: float = 2.0                # [RECON] velocity-error universe ±, m/s
    output_range: tuple = (-15.0, 15.0)        # [RECON] deg (x, y) or fraction of m·g (z)
    error_breakpoints: tuple = _EVEN
    rate_breakpoints: tuple = _EVEN
    output_breakpoints: tuple = _EVEN
    rules: tuple = field(default_factory=recon_rules)
    defuzz: str = "centroid"
    integral_gain: float = 0.0                 # output units per (m·s); 0 = no integral path
    integral_limit: float = DEFAULT_XY_INTEGRAL_LIMIT_DEG   # |integral term| clamp, output units;
                                               # [RECON] x/y: 2 × the worst mean wind's lean (a study
                                               # resolves it from its own [vehicle] and [wind] where
                                               # the key is unset: wind_integral_limit_deg); z: 0.1
    acceleration_feedforward: float = 0.0      # gain on the reference acceleration (1 = exact lean
                                               # / thrust for it); 0 = none [PAPER structure]

    @classmethod
    def from_dict(cls, d: dict, axis: str) -> "FuzzyAxisConfig":
        prefix = f"fuzzy.{axis}"
        require(isinstance(d, dict), prefix, d, "a table")
        out_key = "output_range_hover" if axis == "z" else "output_range_deg"
        base = cls.default(axis)
        allowed = ("error_range_m", "rate_range_m_s", out_key, "error_breakpoints",
                   "rate_breakpoints", "output_breakpoints", "rules", "defuzz", "integral_gain",
                   "integral_limit", "acceleration_feedforward")
        from qftjax.config.schema import check_keys
        check_keys(d, allowed, prefix)
        kw: dict[str, Any] = {}
        for k in ("error_range_m", "rate_range_m_s"):
            v = d.get(k, getattr(base, k))
            require(finite_number(v) and v > 0, f"{prefix}.{k}", v,
                    "a finite number > 0")
            kw[k] = float(v)
        rng = d.get(out_key, base.output_range)
        require(isinstance(rng, (list, tuple)) and len(rng) == 2 and all(_is_num(v) for v in rng)
                and all(finite_number(v) for v in rng) and rng[0] < rng[1], f"{prefix}.{out_key}",
                rng, "[lo, hi] with lo < hi")
        if axis == "z":
            require(rng[0] > 0, f"{prefix}.{out_key}", rng, "fractions of m·g with lo > 0")
        kw["output_range"] = (float(rng[0]), float(rng[1]))
        for k in ("error_breakpoints", "rate_breakpoints", "output_breakpoints"):
            v = d.get(k, getattr(base, k))
            require(isinstance(v, (list, tuple)) and all(_is_num(x) for x in v), f"{prefix}.{k}",
                    v, f"{N_LABELS} numbers")
            validate_breakpoints(np.asarray(v, dtype=float), f"{prefix}.{k}")
            kw[k] = tuple(float(x) for x in v)
        kw["rules"] = validate_rules(d.get("rules", base.rules), f"{prefix}.rules")
        kw["defuzz"] = d.get("defuzz", base.defuzz)
        require(kw["defuzz"] in DEFUZZ_METHODS, f"{prefix}.defuzz", kw["defuzz"],
                f"one of {DEFUZZ_METHODS}")
        for k, strict in (("integral_gain", False), ("integral_limit", True)):
            v = d.get(k, getattr(base, k))
            require(finite_number(v) and (v > 0 if strict else v >= 0),
                    f"{prefix}.{k}", v, f"a finite number {'>' if strict else '>='} 0 (output "
                    f"units{' per m·s' if k == 'integral_gain' else ''})")
            kw[k] = float(v)
        v = d.get("acceleration_feedforward", base.acceleration_feedforward)
        require(finite_number(v) and 0.0 <= v <= 2.0,
                f"{prefix}.acceleration_feedforward", v, "a number in [0, 2] (1 = full feedforward)")
        kw["acceleration_feedforward"] = float(v)
        return cls(**kw)

    @classmethod
    def default(cls, axis: str) -> "FuzzyAxisConfig":
        if axis == "z":
            return cls(error_range_m=2.0, rate_range_m_s=1.0, output_range=(0.7, 1.3),
                       integral_limit=0.1)
        return cls()

    @staticmethod
    def output_scale(axis: str, mass_kg: float) -> float:
        """Internal output unit per config output unit: rad/deg (x, y) or N per m·g (z)."""
        return mass_kg * GRAVITY if axis == "z" else math.pi / 180.0

    def build(self, axis: str, mass_kg: float) -> FuzzyController:
        from qftjax.fuzzy import make_controller
        lo, hi = self.output_range
        if axis == "z":
            scale = mass_kg * GRAVITY
        else:
            scale = math.pi / 180.0
        return make_controller(self.error_breakpoints, self.rate_breakpoints,
                               self.output_breakpoints, err_gain=1.0 / self.error_range_m,
                               rate_gain=1.0 / self.rate_range_m_s,
                               out_gain=scale * (hi - lo) / 2.0, out_offset=scale * (hi + lo) / 2.0,
                               rules=self.rules, defuzz=self.defuzz, field_prefix=f"fuzzy.{axis}")


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


@dataclass(frozen=True)
class FuzzyPositionConfig:
    """The ``[fuzzy]`` config table: ``yaw_p``, ``mass_kg`` and sub-tables ``x``, ``y``, ``z``."""

    x: FuzzyAxisConfig = field(default_factory=lambda: FuzzyAxisConfig.default("x"))
    y: FuzzyAxisConfig = field(default_factory=lambda: FuzzyAxisConfig.default("y"))
    z: FuzzyAxisConfig = field(default_factory=lambda: FuzzyAxisConfig.default("z"))
    yaw_p: float = 0.0         # 1/s; 0 = yaw-rate setpoint 0 [PAPER]
    mass_kg: float = 1.5       # [RECON] nominal mass for the thrust universe m·g·[lo, hi]

    @classmethod
    def from_dict(cls, d: dict | None) -> "FuzzyPositionConfig":
        d = {} if d is None else d
        require(isinstance(d, dict), "fuzzy", d, "a table")
        from qftjax.config.schema import check_keys
        check_keys(d, ("x", "y", "z", "yaw_p", "mass_kg"), "fuzzy")
        kw = {a: FuzzyAxisConfig.from_dict(d.get(a, {}), a) for a in ("x", "y", "z")}
        yaw_p = d.get("yaw_p", 0.0)
        require(finite_number(yaw_p) and yaw_p >= 0, "fuzzy.yaw_p", yaw_p,
                "a finite number >= 0 (1/s)")
        mass = d.get("mass_kg", 1.5)
        require(finite_number(mass) and mass > 0, "fuzzy.mass_kg", mass,
                "a finite number > 0 (kg)")
        return cls(yaw_p=float(yaw_p), mass_kg=float(mass), **kw)

    def build(self, mass_kg: float | None = None) -> "FuzzyPositionController":
        """The controller; ``mass_kg`` overrides the nominal mass used for the thrust universe."""
        import jax.numpy as jnp

        from sims.controllers.fuzzy_position import FuzzyPositionController
        m = self.mass_kg if mass_kg is None else float(mass_kg)
        require(math.isfinite(m) and m > 0, "fuzzy.mass_kg", m, "a finite number > 0 (kg)")
        axes = (self.x, self.y, self.z)
        ki = lim = None
        if any(a.integral_gain > 0 for a in axes):     # the optional position-loop integral path
            sc = [FuzzyAxisConfig.output_scale(n, m) for n in "xyz"]
            ki = jnp.asarray([a.integral_gain * s for a, s in zip(axes, sc)], jnp.float64)
            lim = jnp.asarray([a.integral_limit * s for a, s in zip(axes, sc)], jnp.float64)
        ff = None
        if any(a.acceleration_feedforward > 0 for a in axes):   # the optional reference-acceleration path
            ff = jnp.asarray([a.acceleration_feedforward for a in axes], jnp.float64)
        return FuzzyPositionController(self.x.build("x", m), self.y.build("y", m),
                                       self.z.build("z", m), jnp.asarray(self.yaw_p, jnp.float64),
                                       ki, lim, ff, None if ff is None else jnp.asarray(m, jnp.float64))


__all__ = ["DEFAULT_XY_INTEGRAL_LIMIT_DEG", "INTEGRAL_LIMIT_SAFETY", "FuzzyAxisConfig", "FuzzyPositionConfig",
           "wind_integral_limit_deg", "wind_lean_deg"]
