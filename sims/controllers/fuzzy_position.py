"""Fuzzy position controllers (paper: three Mamdani controllers x → pitch, y → roll, z → thrust).

Inputs per axis: position error ``e = ref.pos − obs.pos`` and velocity error
``ė = ref.vel − obs.vel``. The horizontal errors are rotated from the world frame into the
heading frame by the measured yaw ψ (``e_b = R_z(ψ)ᵀ e_w``), so the x controller acts along the
body's forward axis and the y controller along its left axis.

Sign convention (world "z up", x forward, y left; body FLU; Z-Y-X Euler angles, as in
:mod:`sims.controllers.base` and the mixer in :mod:`sims.vehicle`): near hover the body
acceleration is ``a_x ≈ +g·θ`` and ``a_y ≈ −g·φ``. Hence ``pitch = +u_x`` (a positive error
ahead gives positive pitch, accelerating toward +x) and ``roll = −u_y`` (a positive error to the
left gives negative roll, accelerating toward +y). Thrust is the z controller's output in N (its
universe is m·g·[0.7, 1.3] by default, no tilt compensation).

Yaw: ``yaw_rate = yaw_p · wrap(ref.yaw − ψ)``; the default ``yaw_p = 0`` is the paper's yaw-rate
setpoint 0 [PAPER]. In attitude-reference mode (``ref.use_attitude_ref``, gimbal tests) roll and
pitch come from ``ref.euler`` and thrust still from the z controller.

Defaults are the reconstruction [RECON] of sims/configs/reconstruction.md, not the paper's
numbers: universes x/y error ±4 m, z ±2 m, x/y velocity error ±2 m/s, z ±1 m/s, angle outputs
±15°, thrust m·g·[0.7, 1.3] (m = 1.5 kg nominal), five evenly spaced MFs, rule output =
round((e+ė)/2), centroid.
With these defaults the centroid saturates at ±5/6 of the output half-range (±12.5°, and
m·g·(1 ± 0.25)) when both inputs are beyond their universes: the PB set is a half-triangle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import require
from qftjax.fuzzy import (
    DEFUZZ_METHODS,
    N_LABELS,
    FuzzyController,
    make_controller,
    recon_rules,
    validate_breakpoints,
    validate_rules,
)
from sims.controllers.base import AttitudeSetpoint, Observation, Reference

GRAVITY = 9.80665  # m/s^2
_EVEN = (-1.0, -0.5, 0.0, 0.5, 1.0)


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
    integral_limit: float = 5.0                # |integral term| clamp, output units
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
            require(_is_num(v) and math.isfinite(v) and v > 0, f"{prefix}.{k}", v,
                    "a finite number > 0")
            kw[k] = float(v)
        rng = d.get(out_key, base.output_range)
        require(isinstance(rng, (list, tuple)) and len(rng) == 2 and all(_is_num(v) for v in rng)
                and all(math.isfinite(v) for v in rng) and rng[0] < rng[1], f"{prefix}.{out_key}",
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
            require(_is_num(v) and math.isfinite(v) and (v > 0 if strict else v >= 0),
                    f"{prefix}.{k}", v, f"a finite number {'>' if strict else '>='} 0 (output "
                    f"units{' per m·s' if k == 'integral_gain' else ''})")
            kw[k] = float(v)
        v = d.get("acceleration_feedforward", base.acceleration_feedforward)
        require(_is_num(v) and math.isfinite(v) and 0.0 <= v <= 2.0,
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
        require(_is_num(yaw_p) and math.isfinite(yaw_p) and yaw_p >= 0, "fuzzy.yaw_p", yaw_p,
                "a finite number >= 0 (1/s)")
        mass = d.get("mass_kg", 1.5)
        require(_is_num(mass) and math.isfinite(mass) and mass > 0, "fuzzy.mass_kg", mass,
                "a finite number > 0 (kg)")
        return cls(yaw_p=float(yaw_p), mass_kg=float(mass), **kw)

    def build(self, mass_kg: float | None = None) -> "FuzzyPositionController":
        """The controller; ``mass_kg`` overrides the nominal mass used for the thrust universe."""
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


def wrap_angle(a):
    """Wrap an angle to [−π, π)."""
    return (a + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class FuzzyPositionState:
    """State of :class:`FuzzyPositionController`: none (the Mamdani maps are static), or with
    the integral path the integral terms (3,) in output units (rad, rad, N)."""

    integ: jax.Array | None = None


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class FuzzyPositionController:
    """PositionController: x → pitch (rad), y → roll (rad), z → thrust (N); stateless unless
    the optional integral path is on (``ki`` not None): then a parallel integral term
    ``u_i = clip(u_i + ki·e·dt, ±i_limit)`` per axis (heading-frame x/y error, world z error;
    clamp anti-windup; frozen in attitude-reference mode) is added to each fuzzy output before
    the sign convention (pitch = u_x + u_ix, roll = −(u_y + u_iy), thrust = u_z + u_iz).

    Optional reference-acceleration feedforward (``ff`` (3,) not None) [RECON, not the paper's]:
    the heading-frame reference acceleration scaled by ``ff`` is turned into the lean that
    produces it (pitch += atan(ff_x·a_fwd/g), roll += atan(−ff_y·a_left·cos θ_ff/g)) and into
    thrust (+= ff_z·m·a_z, m = ``ff_mass_kg``), as AC_PosControl adds its reference acceleration."""

    x: FuzzyController
    y: FuzzyController
    z: FuzzyController
    yaw_p: jax.Array           # 1/s
    ki: jax.Array | None = None        # (3,) rad/(m·s), rad/(m·s), N/(m·s)
    i_limit: jax.Array | None = None   # (3,) rad, rad, N
    ff: jax.Array | None = None        # (3,) reference-acceleration feedforward gains (1 = full)
    ff_mass_kg: jax.Array | None = None  # () mass for the thrust feedforward, kg

    def init(self) -> FuzzyPositionState:
        if self.ki is None:
            return FuzzyPositionState()
        return FuzzyPositionState(jnp.zeros(3))

    def errors(self, obs: Observation, ref: Reference):
        """Heading-frame x/y and world z errors: ((ex, ey, ez), (vx, vy, vz))."""
        e = ref.pos - obs.pos
        v = ref.vel - obs.vel
        c, s = jnp.cos(obs.euler[2]), jnp.sin(obs.euler[2])
        return ((c * e[0] + s * e[1], -s * e[0] + c * e[1], e[2]),
                (c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]))

    def commands(self, obs: Observation, ref: Reference):
        """(roll rad, pitch rad, thrust N) from the fuzzy maps alone (no integral path)."""
        (ex, ey, ez), (vx, vy, vz) = self.errors(obs, ref)
        return -self.y(ey, vy), self.x(ex, vx), self.z(ez, vz)

    def feedforward(self, obs: Observation, ref: Reference):
        """(roll rad, pitch rad, thrust N) of the reference acceleration (see class doc)."""
        ff, ff_mass_kg = self.ff, self.ff_mass_kg
        assert ff is not None and ff_mass_kg is not None   # the feedforward path is on (build sets both)
        a = ref.acc
        c, s = jnp.cos(obs.euler[2]), jnp.sin(obs.euler[2])
        a_fwd = ff[0] * (c * a[0] + s * a[1])
        a_left = ff[1] * (-s * a[0] + c * a[1])
        pitch = jnp.arctan(a_fwd / GRAVITY)
        roll = jnp.arctan(-a_left * jnp.cos(pitch) / GRAVITY)
        return roll, pitch, ff[2] * ff_mass_kg * a[2]

    def step(self, state: FuzzyPositionState, obs: Observation, ref: Reference, dt: float):
        roll, pitch, thrust = self.commands(obs, ref)
        att = ref.use_attitude_ref
        if self.ki is not None:
            # the integral path is on: init() gave the state its integral, build() the limits
            assert state.integ is not None and self.i_limit is not None
            e = jnp.stack(self.errors(obs, ref)[0])
            ui = jnp.clip(state.integ + self.ki * e * dt, -self.i_limit, self.i_limit)
            ui = jnp.where(att, state.integ, ui).astype(state.integ.dtype)
            roll, pitch, thrust = roll - ui[1], pitch + ui[0], thrust + ui[2]
            state = FuzzyPositionState(ui)
        if self.ff is not None:
            roll_ff, pitch_ff, thrust_ff = self.feedforward(obs, ref)
            roll, pitch, thrust = roll + roll_ff, pitch + pitch_ff, thrust + thrust_ff
        roll = jnp.where(att, ref.euler[0], roll)
        pitch = jnp.where(att, ref.euler[1], pitch)
        yaw_rate = self.yaw_p * wrap_angle(ref.yaw - obs.euler[2])
        dtype = jnp.result_type(obs.pos)
        sp = AttitudeSetpoint(roll=roll.astype(dtype), pitch=pitch.astype(dtype),
                              yaw_rate=jnp.asarray(yaw_rate).astype(dtype),
                              thrust=thrust.astype(dtype))
        return sp, state

    def astype(self, dtype) -> "FuzzyPositionController":
        """Same controller with every leaf cast to ``dtype`` (e.g. float32 for the simulator)."""
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), self)


def resolve_config(study) -> tuple[FuzzyPositionConfig, float]:
    """(fuzzy config, thrust-universe mass) of a ``sims.study.StudyConfig``: the study resolved
    the mass at load (``[fuzzy] mass_kg`` if given, else the ``[vehicle]`` nominal mass)."""
    return study.fuzzy, study.fuzzy.mass_kg


def controller_from_config(study) -> FuzzyPositionController:
    """The fuzzy position controller of a study (see :func:`resolve_config`)."""
    cfg, mass = resolve_config(study)
    return cfg.build(mass)


def default_controller(mass_kg: float | None = None) -> FuzzyPositionController:
    """The [RECON] default fuzzy position controller."""
    return FuzzyPositionConfig().build(mass_kg)


__all__ = ["FuzzyAxisConfig", "FuzzyPositionConfig", "FuzzyPositionController", "FuzzyPositionState",
           "controller_from_config", "default_controller", "resolve_config", "wrap_angle"]
