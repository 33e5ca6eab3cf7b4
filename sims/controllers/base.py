"""The controller interface shared by the simulator and every controller.

A cascade runs a *position* controller at the outer rate (100 Hz by default) and an *attitude*
controller at the inner rate (400 Hz by default). Both are pure: ``init`` returns the state pytree,
``step`` maps (state, inputs) to (output, new state). Numbers are pytree leaves so gradients
reach them. SI units throughout; angles in rad; world frame is NED-free "z up" (ENU-like:
x forward/east, y left/north, z up); body rates (p, q, r) in rad/s.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, TypeVar, dataclass_transform

import jax
import jax.numpy as jnp

_T = TypeVar("_T")


@dataclass_transform(frozen_default=True)     # lets type checkers see the frozen dataclass
def pytree(cls: type[_T]) -> type[_T]:
    """A frozen dataclass registered as a JAX pytree (every field a child)."""
    return jax.tree_util.register_dataclass(dataclass(frozen=True)(cls))


@pytree
class Observation:
    """What the controllers see (after sensor noise and filtering)."""

    pos: jax.Array          # (3,) world position, m
    vel: jax.Array          # (3,) world velocity, m/s
    euler: jax.Array        # (3,) roll, pitch, yaw, rad
    rates: jax.Array        # (3,) body rates p, q, r, rad/s
    euler_filt: jax.Array   # (3,) low-pass filtered Euler angles (for derivative action), rad
    acc: jax.Array | None = None  # (3,) estimated world acceleration (gravity removed), m/s²;
                                  # None when no navigation model runs (static: pytree structure)


@pytree
class Reference:
    """Reference at the current tick, from the trajectory generator."""

    pos: jax.Array          # (3,) m
    vel: jax.Array          # (3,) m/s
    acc: jax.Array          # (3,) m/s^2
    yaw: jax.Array          # () rad
    euler: jax.Array        # (3,) attitude reference used when the position loop is bypassed, rad
    use_attitude_ref: jax.Array  # () bool: True = gimbal/attitude-step mode (position loop off)


@pytree
class AttitudeSetpoint:
    """Output of the position loop, input of the attitude loop."""

    roll: jax.Array         # () rad
    pitch: jax.Array        # () rad
    yaw_rate: jax.Array     # () rad/s
    thrust: jax.Array       # () collective thrust, N


class PositionController(Protocol):
    def init(self) -> Any: ...

    def step(self, state: Any, obs: Observation, ref: Reference, dt: float
             ) -> tuple[AttitudeSetpoint, Any]: ...


class AttitudeController(Protocol):
    def init(self) -> Any: ...

    def step(self, state: Any, obs: Observation, sp: AttitudeSetpoint, dt: float
             ) -> tuple[jax.Array, Any]:
        """Return body torques (3,) in N·m and the new state."""
        ...


def zeros3() -> jax.Array:
    return jnp.zeros(3)
