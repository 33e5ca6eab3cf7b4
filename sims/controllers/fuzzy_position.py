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

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from qftjax.fuzzy import FuzzyController
from sims.controllers.base import AttitudeSetpoint, Observation, Reference
from sims.controllers.fuzzy_config import FuzzyAxisConfig, FuzzyPositionConfig  # the [fuzzy] section (no JAX)

GRAVITY = 9.80665  # m/s^2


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
