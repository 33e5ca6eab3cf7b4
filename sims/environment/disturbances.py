"""External disturbances: constant/windowed force and torque, the paper's hanging mass.

The gimbal mode (translation locked, rotation free, viscous gimbal friction) is a property of the
simulation (``SimConfig.mode = "gimbal"``, ``SimConfig.gimbal_friction``), see sims/rollout/.

Hanging mass [PAPER structure, RECON numbers]: a mass ``mass`` on a string of length
``string_m`` tied under rotor ``rotor`` (1..4), held in the rotor plane and released at
``release_s``. It falls freely for sqrt(2 L/g) s (no force on the vehicle), the string goes taut
at speed sqrt(2 g L) and a snatch impulse m v is delivered over ``snatch_s`` s, then the weight m g
hangs for ``hang_s`` s and is removed linearly over ``removal_s`` s. The force acts downward (world)
at the rotor's body position, so it gives a torque m g l about the pitch (or roll) axis and, in
free flight, also a net force. The mass's own swing is not modelled.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import require
from sims.vehicle.params import GRAVITY, rotor_geometry


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Disturbance:
    """All terms; zeros disable them. Leaves are scalars (shared) or batched like the plants.

    force_w (3) N world and torque_b (3) N m body, active for on_s <= t < off_s.
    Hanging mass: mass (kg), string_m (m), release_s, snatch_s, hang_s, removal_s (s);
    ``rotor`` (1..4, static) and ``frame`` (static) fix the attachment point (arm from ``arm_m``).
    """

    force_w: jax.Array = field(default_factory=lambda: jnp.zeros(3))
    torque_b: jax.Array = field(default_factory=lambda: jnp.zeros(3))
    on_s: float | jax.Array = 0.0
    off_s: float | jax.Array = 1e9
    mass: float | jax.Array = 0.0
    string_m: float | jax.Array = 0.63
    arm_m: float | jax.Array = 0.25
    release_s: float | jax.Array = 2.0
    snatch_s: float | jax.Array = 0.02
    hang_s: float | jax.Array = 1.0
    removal_s: float | jax.Array = 1.0
    rotor: int = field(default=3, metadata=dict(static=True))
    frame: str = field(default="+", metadata=dict(static=True))

    def validate(self):
        for k in ("on_s", "off_s", "mass", "string_m", "arm_m", "release_s", "snatch_s",
                  "hang_s", "removal_s"):
            v = np.asarray(getattr(self, k), float)
            require(bool(np.all(np.isfinite(v)) and np.all(v >= 0)), f"disturbance.{k}", v,
                    "finite values >= 0")
        for k in ("snatch_s", "removal_s", "string_m"):
            require(bool(np.all(np.asarray(getattr(self, k)) > 0)), f"disturbance.{k}",
                    getattr(self, k), "> 0")
        for k in ("force_w", "torque_b"):
            v = np.asarray(getattr(self, k), float)
            require(v.shape[-1:] == (3,) and bool(np.all(np.isfinite(v))), f"disturbance.{k}", v,
                    "3 finite numbers")
        require(self.rotor in (1, 2, 3, 4), "disturbance.rotor", self.rotor, "1, 2, 3 or 4")
        rotor_geometry(self.frame)
        return self

    def hanging_force(self, t):
        """Magnitude (N, downward) of the string force at time t."""
        t_ff = jnp.sqrt(2 * self.string_m / GRAVITY)
        v_taut = jnp.sqrt(2 * GRAVITY * self.string_m)
        t1 = self.release_s + t_ff
        t2 = t1 + self.snatch_s
        t3 = t1 + self.hang_s
        w = self.mass * GRAVITY
        ramp = jnp.clip(1 - (t - t3) / self.removal_s, 0.0, 1.0)
        f = jnp.where(t < t1, 0.0, jnp.where(t < t3, w, w * ramp))
        return f + jnp.where((t >= t1) & (t < t2), self.mass * v_taut / self.snatch_s, 0.0)

    def terms(self, t):
        """(force_w, torque_b, point_force_w, point_b) 3-tuples at time t."""
        on = (t >= self.on_s) & (t < self.off_s)
        fw = tuple(jnp.where(on, self.force_w[i], 0.0) for i in range(3))
        tb = tuple(jnp.where(on, self.torque_b[i], 0.0) for i in range(3))
        xy, _ = rotor_geometry(self.frame)
        i = self.rotor - 1
        pb = (self.arm_m * float(xy[i, 0]), self.arm_m * float(xy[i, 1]), 0.0 * self.arm_m)
        fz = -self.hanging_force(t)
        z = jnp.zeros_like(fz)
        return fw, tb, (z, z, fz), pb


def hanging_mass(mass_kg: float = 0.1, string_m: float = 0.63, rotor: int = 3,
                 release_s: float = 2.0, hang_s: float = 1.0, removal_s: float = 1.0,
                 snatch_s: float = 0.02, arm_m: float = 0.25, frame: str = "+") -> Disturbance:
    """The paper's test (100 g, 0.63 m, rotor 3, release ~2 s, 1 s hang, 1 s removal)."""
    require(math.isfinite(mass_kg) and mass_kg >= 0, "disturbance.mass", mass_kg, ">= 0 kg")
    return Disturbance(mass=mass_kg, string_m=string_m, rotor=rotor, release_s=release_s,
                       hang_s=hang_s, removal_s=removal_s, snatch_s=snatch_s, arm_m=arm_m,
                       frame=frame).validate()


def none() -> Disturbance:
    return Disturbance()
