"""A PID-class cascade implementing the controller interface (used by the simulator's tests and
the throughput benchmark; the paper's controllers live beside it).

Position (100 Hz): a_des = acc_ref + kp_xy/z (p_ref - p) + kd (v_ref - v) + ki integral; thrust
m_nom (g + a_z)/(cos roll cos pitch); lean angles from the horizontal acceleration rotated by yaw,
with the "z up, x forward, y left" convention (a_x ~ +g pitch, a_y ~ -g roll), clipped.
Attitude (400 Hz): per-axis PID on the angle error, derivative on the measured rate, scaled by
the nominal inertia; yaw: P on the rate error. Gains are pytree leaves (differentiable).
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from sims.controllers.base import AttitudeSetpoint, Observation, Reference
from sims.vehicle.params import GRAVITY


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PIDPositionState:
    integ: jax.Array        # (3,) position-error integral, m s


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PIDAttitudeState:
    integ: jax.Array        # (2,) roll, pitch angle-error integral, rad s


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PIDPosition:
    kp_xy: float | jax.Array = 1.2
    kd_xy: float | jax.Array = 1.8
    ki_xy: float | jax.Array = 0.1
    kp_z: float | jax.Array = 4.0
    kd_z: float | jax.Array = 3.0
    ki_z: float | jax.Array = 1.0
    k_yaw: float | jax.Array = 1.0
    mass: float | jax.Array = 1.5          # nominal mass for the thrust feed-forward, kg
    max_lean: float | jax.Array = 0.6      # rad
    i_limit: float | jax.Array = 2.0       # integrator limit, m s

    def init(self) -> PIDPositionState:
        return PIDPositionState(jnp.zeros(3))

    def step(self, state: PIDPositionState, obs: Observation, ref: Reference, dt: float):
        e = ref.pos - obs.pos
        ev = ref.vel - obs.vel
        integ = jnp.clip(state.integ + e * dt, -self.i_limit, self.i_limit)
        kp = jnp.stack([self.kp_xy, self.kp_xy, self.kp_z])
        kd = jnp.stack([self.kd_xy, self.kd_xy, self.kd_z])
        ki = jnp.stack([self.ki_xy, self.ki_xy, self.ki_z])
        a = ref.acc + kp * e + kd * ev + ki * integ
        roll, pitch, yaw = obs.euler[0], obs.euler[1], obs.euler[2]
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        pitch_d = jnp.clip((a[0] * c + a[1] * s) / GRAVITY, -self.max_lean, self.max_lean)
        roll_d = jnp.clip((a[0] * s - a[1] * c) / GRAVITY, -self.max_lean, self.max_lean)
        tilt = jnp.maximum(jnp.cos(roll) * jnp.cos(pitch), 0.5)
        thrust = self.mass * (GRAVITY + a[2]) / tilt
        dyaw = jnp.arctan2(jnp.sin(ref.yaw - yaw), jnp.cos(ref.yaw - yaw))
        return AttitudeSetpoint(roll=roll_d, pitch=pitch_d, yaw_rate=self.k_yaw * dyaw,
                                thrust=thrust), PIDPositionState(integ)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PIDAttitude:
    kp: float | jax.Array = 60.0       # 1/s^2 (times the nominal inertia -> N m/rad)
    kd: float | jax.Array = 12.0       # 1/s
    ki: float | jax.Array = 20.0       # 1/s^3
    kr_yaw: float | jax.Array = 8.0    # 1/s (yaw-rate loop)
    ixx: float | jax.Array = 0.029
    iyy: float | jax.Array = 0.029
    izz: float | jax.Array = 0.055
    i_limit: float | jax.Array = 0.2   # rad s

    def init(self) -> PIDAttitudeState:
        return PIDAttitudeState(jnp.zeros(2))

    def step(self, state: PIDAttitudeState, obs: Observation, sp: AttitudeSetpoint, dt: float):
        e = jnp.stack([sp.roll, sp.pitch]) - obs.euler[:2]
        integ = jnp.clip(state.integ + e * dt, -self.i_limit, self.i_limit)
        u = self.kp * e - self.kd * obs.rates[:2] + self.ki * integ
        tau = jnp.stack([self.ixx * u[0], self.iyy * u[1],
                         self.izz * self.kr_yaw * (sp.yaw_rate - obs.rates[2])])
        return tau, PIDAttitudeState(integ)
