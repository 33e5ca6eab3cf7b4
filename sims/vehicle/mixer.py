"""Mixer: (collective thrust, body torques) -> rotor-speed commands, and its inverse.

Component form (tuples of scalars) so that, under ``vmap``, every quantity is a flat (batch,)
array. Allocation for rotor i at (l x_i, l y_i) with spin s_i (+1 = CCW from above):
T = sum f_i, tau_x = l sum y_i f_i, tau_y = -l sum x_i f_i, tau_z = -(d/b) sum s_i f_i, f_i = b Omega_i^2.
The four rows are orthogonal for both frames, so the inverse is closed-form:
f_i = T/4 + tau_x y_i/(2l) - tau_y x_i/(2l) - s_i tau_z b/(4d).
"""
from __future__ import annotations

import jax.numpy as jnp

from .params import VehicleParams, rotor_geometry


def rotor_thrusts(p: VehicleParams, thrust, torque):
    """Per-rotor thrusts f_i (N) for collective ``thrust`` (N) and ``torque`` (3 components, N m)."""
    xy, spin = rotor_geometry(p.frame)
    tx, ty, tz = torque
    k = p.d / p.b
    return tuple(thrust / 4.0 + tx * float(xy[i, 1]) / (2.0 * p.arm)
                 - ty * float(xy[i, 0]) / (2.0 * p.arm) - float(spin[i]) * tz / (4.0 * k)
                 for i in range(4))


def mix(p: VehicleParams, thrust, torque):
    """Rotor-speed commands (4-tuple, rad/s) clipped to [omega_min, omega_max], and a saturation flag.

    The flag is True when any rotor needed a speed outside the limits.
    """
    f = rotor_thrusts(p, thrust, torque)
    lo2 = p.omega_min ** 2
    hi2 = p.omega_max ** 2
    sq = tuple(fi / p.b for fi in f)
    sat = jnp.zeros((), bool)
    for s in sq:
        sat = sat | (s < lo2) | (s > hi2)
    cmd = tuple(jnp.sqrt(jnp.clip(s, lo2, hi2)) for s in sq)
    return cmd, sat


def mix_unclipped(p: VehicleParams, thrust, torque):
    """Rotor speeds with no limits (negative thrust demands give 0); for tests and linearisation."""
    f = rotor_thrusts(p, thrust, torque)
    return tuple(jnp.sqrt(jnp.maximum(fi / p.b, 0.0)) for fi in f)


def wrench(p: VehicleParams, omega):
    """Inverse of the mixer: rotor speeds (4-tuple, rad/s) -> (thrust N, (tau_x, tau_y, tau_z) N m)."""
    xy, spin = rotor_geometry(p.frame)
    f = tuple(p.b * w * w for w in omega)
    thrust = f[0] + f[1] + f[2] + f[3]
    tx = p.arm * sum(float(xy[i, 1]) * f[i] for i in range(4))
    ty = -p.arm * sum(float(xy[i, 0]) * f[i] for i in range(4))
    tz = -p.d * sum(float(spin[i]) * omega[i] * omega[i] for i in range(4))
    return thrust, (tx, ty, tz)


def allocation_matrix(p: VehicleParams):
    """4x4 matrix M with [T, tau_x, tau_y, tau_z] = M @ f (unbatched params)."""
    xy, spin = rotor_geometry(p.frame)
    k = p.d / p.b
    rows = [jnp.ones(4) * 1.0, p.arm * jnp.asarray(xy[:, 1]), -p.arm * jnp.asarray(xy[:, 0]),
            -k * jnp.asarray(spin)]
    return jnp.stack(rows)
