"""Vehicle parameters as a pytree (scalars or a leading batch axis) and the vehicle config.

Defaults are the reconstruction [RECON] of sims/configs/reconstruction.md (a PX4-SITL-"iris"-like
1.5 kg "+" quadrotor), *not* numbers from the paper. The same ParameterBox samples feed the QFT
templates (through :mod:`sims.vehicle.linearise`) and the simulator. The ``[vehicle]`` section
(:class:`VehicleConfig`), the names, defaults and physical checks live in
:mod:`sims.vehicle.vehicle_config` (no JAX) and are re-exported here.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp

from qftjax.arrays import Array, NDArray
from sims.vehicle.vehicle_config import (  # re-exported: the section and the checks (no JAX)
    GRAVITY,
    PARAM_NAMES,
    RECON_VEHICLE,
    VehicleConfig,
    param_arrays,
    rotor_geometry,
    validate_values,
)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class VehicleParams:
    """Quadrotor parameters (SI). Each leaf is a scalar or has one leading batch axis: a
    ``jax.Array`` (what :func:`make_params` returns) or a host NumPy array (the values it checks
    before converting them, or a batch gathered on the host).

    ``frame`` ("+" or "x") is static structure. "+" rotors: 1 front (+x), 2 right (-y), 3 rear
    (-x), 4 left (+y); "x" rotors: 1 front-right, 2 rear-right, 3 rear-left, 4 front-left.
    Rotors 1 and 3 spin counter-clockwise seen from above (reaction torque -z), 2 and 4 clockwise.
    """

    mass: Array | NDArray
    ixx: Array | NDArray
    iyy: Array | NDArray
    izz: Array | NDArray
    arm: Array | NDArray
    b: Array | NDArray
    d: Array | NDArray
    tau_m: Array | NDArray
    drag_lin_xy: Array | NDArray
    drag_lin_z: Array | NDArray
    drag_quad_xy: Array | NDArray
    drag_quad_z: Array | NDArray
    rotor_inertia: Array | NDArray
    omega_min: Array | NDArray
    omega_max: Array | NDArray
    frame: str = field(default="+", metadata=dict(static=True))

    @property
    def batch_size(self) -> int | None:
        s = jnp.shape(self.mass)
        return s[0] if s else None

    def hover_omega(self):
        """Rotor speed at hover, rad/s."""
        return jnp.sqrt(self.mass * GRAVITY / (4.0 * self.b))

    def astype(self, dtype) -> "VehicleParams":
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)

    def index(self, i) -> "VehicleParams":
        return jax.tree_util.tree_map(lambda x: x[i], self)


def validate_params(p: VehicleParams) -> None:
    """Raise QFTInputError on non-physical or non-finite values (host-side, concrete arrays)."""
    validate_values({n: getattr(p, n) for n in PARAM_NAMES}, p.frame)


def make_params(values: dict | None = None, frame: str = "+", dtype=jnp.float64,
                validate: bool = True) -> VehicleParams:
    """Build VehicleParams from a (possibly partial) dict of scalars or arrays.

    Missing names take the [RECON] nominal; scalars broadcast against batched leaves, so a
    ``ParameterBox.sample`` dict (each entry shape (n,)) gives a batch of n plants. Unknown keys
    raise QFTInputError.
    """
    arrs = param_arrays(values, validate=validate, frame=frame)
    return VehicleParams(**arrs, frame=frame).astype(dtype)


def with_values(p: VehicleParams, **kw) -> VehicleParams:
    """Copy of ``p`` with some leaves replaced."""
    return replace(p, **kw)


__all__ = ["VehicleParams", "VehicleConfig", "make_params", "validate_params", "rotor_geometry",
           "GRAVITY", "PARAM_NAMES", "RECON_VEHICLE", "with_values"]
