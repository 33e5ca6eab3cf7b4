"""6-DOF rigid-body quadrotor with first-order rotor lag, drag and gyroscopic coupling; its RK4
step (the integrators over a control tick: :mod:`sims.vehicle.integrators`).

Frames: world "z up" (x forward, y left, z up), body (x nose, y left, z up); attitude is a unit
quaternion (w, x, y, z) body->world; Euler angles (roll, pitch, yaw; ZYX) are an output. With
this convention positive pitch tilts thrust toward +x (a_x ~ +g*pitch) and positive roll toward
-y (a_y ~ -g*roll).

Everything is written in scalar components (tuples), so that after ``vmap`` every operation
acts on flat (batch,) arrays: this is what makes the batched simulator fast on CPU.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .params import GRAVITY, VehicleParams, rotor_geometry

STATE_SIZE = 17


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PlantState:
    """pos, vel (world, m, m/s), quat (w, x, y, z), omega (body rates p, q, r, rad/s), rotor (rad/s)."""

    pos: tuple
    vel: tuple
    quat: tuple
    omega: tuple
    rotor: tuple


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Env:
    """Exogenous inputs held over one control tick.

    wind: world air velocity (3) m/s; force_w: external world force (3) N at the CoM;
    torque_b: external body torque (3) N m; point_force_w (3) N applied at body point point_b (3) m.
    """

    wind: tuple
    force_w: tuple
    torque_b: tuple
    point_force_w: tuple
    point_b: tuple

    @staticmethod
    def zero(dtype=jnp.float32):
        z = jnp.zeros((), dtype)
        return Env((z, z, z), (z, z, z), (z, z, z), (z, z, z), (z, z, z))


def rotmat(q):
    """Rotation matrix body->world (row tuples) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def _mv(R, v):
    return tuple(R[i][0] * v[0] + R[i][1] * v[1] + R[i][2] * v[2] for i in range(3))


def _mtv(R, v):
    return tuple(R[0][i] * v[0] + R[1][i] * v[1] + R[2][i] * v[2] for i in range(3))


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def euler_from_quat(q):
    """(roll, pitch, yaw) in rad, ZYX convention."""
    w, x, y, z = q
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quat_from_euler(roll, pitch, yaw):
    cr, sr = jnp.cos(roll / 2), jnp.sin(roll / 2)
    cp, sp = jnp.cos(pitch / 2), jnp.sin(pitch / 2)
    cy, sy = jnp.cos(yaw / 2), jnp.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def hover_state(p: VehicleParams, pos=(0.0, 0.0, 0.0), yaw=0.0, dtype=jnp.float32) -> PlantState:
    """Level hover at ``pos`` with rotors at the hover speed (an equilibrium without wind/drag)."""
    om = jnp.asarray(p.hover_omega(), dtype)
    z = jnp.zeros_like(om)
    q = quat_from_euler(z, z, z + yaw)
    return PlantState(tuple(z + jnp.asarray(c, dtype) for c in pos), (z, z, z),
                      tuple(jnp.asarray(c, dtype) for c in q), (z, z, z), (om, om, om, om))


def derivative(p: VehicleParams, x: PlantState, cmd, env: Env, gimbal: bool = False,
               gimbal_friction=0.0) -> PlantState:
    """Time derivative of the state for rotor-speed commands ``cmd`` (4-tuple, rad/s, already clipped).

    ``gimbal`` (static): translation locked, rotation free about the CoM with viscous friction
    ``gimbal_friction`` (N m s/rad).
    """
    xy, spin = rotor_geometry(p.frame)
    R = rotmat(x.quat)
    om = x.omega
    f = tuple(p.b * w * w for w in x.rotor)
    thrust = f[0] + f[1] + f[2] + f[3]
    tau = [p.arm * sum(float(xy[i, 1]) * f[i] for i in range(4)),
           -p.arm * sum(float(xy[i, 0]) * f[i] for i in range(4)),
           -p.d * sum(float(spin[i]) * x.rotor[i] ** 2 for i in range(4))]
    rotor_dot = tuple((cmd[i] - x.rotor[i]) / p.tau_m for i in range(4))
    # rotor gyroscopic coupling: angular momentum h_r = Jr * sum(s_i Omega_i) along body z
    h_r = p.rotor_inertia * sum(float(spin[i]) * x.rotor[i] for i in range(4))
    h_r_dot = p.rotor_inertia * sum(float(spin[i]) * rotor_dot[i] for i in range(4))
    # external torques (body) incl. the moment of the point force
    fp_b = _mtv(R, env.point_force_w)
    tp = _cross(env.point_b, fp_b)
    tau = [tau[i] + env.torque_b[i] + tp[i] for i in range(3)]
    if gimbal:
        tau = [tau[i] - gimbal_friction * om[i] for i in range(3)]
    J = (p.ixx, p.iyy, p.izz)
    Jw = (J[0] * om[0], J[1] * om[1], J[2] * om[2])
    gyro = _cross(om, Jw)
    gyro_r = (om[1] * h_r, -om[0] * h_r, 0.0)          # omega x (0, 0, h_r)
    om_dot = tuple((tau[i] - gyro[i] - gyro_r[i] - (h_r_dot if i == 2 else 0.0)) / J[i]
                   for i in range(3))
    w, qx, qy, qz = x.quat
    q_dot = (-0.5 * (qx * om[0] + qy * om[1] + qz * om[2]),
             0.5 * (w * om[0] + qy * om[2] - qz * om[1]),
             0.5 * (w * om[1] - qx * om[2] + qz * om[0]),
             0.5 * (w * om[2] + qx * om[1] - qy * om[0]))
    if gimbal:
        zero = jnp.zeros_like(x.vel[0])
        pos_dot = (zero, zero, zero)
        vel_dot = (zero, zero, zero)
    else:
        vr = tuple(x.vel[i] - env.wind[i] for i in range(3))
        vb = _mtv(R, vr)
        cl = (p.drag_lin_xy, p.drag_lin_xy, p.drag_lin_z)
        cq = (p.drag_quad_xy, p.drag_quad_xy, p.drag_quad_z)
        fb = tuple(-(cl[i] * vb[i] + cq[i] * jnp.abs(vb[i]) * vb[i]) for i in range(3))
        fb = (fb[0], fb[1], fb[2] + thrust)
        fw = _mv(R, fb)
        vel_dot = tuple((fw[i] + env.force_w[i] + env.point_force_w[i]) / p.mass
                        for i in range(3))
        vel_dot = (vel_dot[0], vel_dot[1], vel_dot[2] - GRAVITY)
        pos_dot = x.vel
    return PlantState(pos_dot, vel_dot, q_dot, om_dot, rotor_dot)


def axpy(a, dx, x):
    """``x + a·dx`` leaf by leaf (an RK stage state)."""
    return jax.tree_util.tree_map(lambda xi, di: xi + a * di, x, dx)


def fusion_fence(x: PlantState, p: VehicleParams) -> PlantState:
    """Identity (``x / 1``, exact) that makes XLA compute an RK4 stage state once.

    XLA's CPU fusion copies cheap element-wise producers into every consumer, so each of the ~50
    kernels of a substep re-derived the stage states from the previous stages (3585 arithmetic ops
    per RK4 step instead of ~2000). A division counts as expensive and is not copied, so dividing
    by an exact runtime 1 (``m / m``, per sample under ``vmap``) materialises the stage once
    (measured: 15 % less CPU time per step, same results to rounding). Gradients are unaffected.
    """
    one = jax.lax.stop_gradient(p.mass / p.mass)
    return jax.tree_util.tree_map(lambda a: a / one, x)


def rk4_step(p: VehicleParams, x: PlantState, cmd, env: Env, h, gimbal: bool = False,
             gimbal_friction=0.0) -> PlantState:
    """One classical RK4 step of length ``h`` (s) with inputs held constant."""
    f = lambda s: derivative(p, fusion_fence(s, p), cmd, env, gimbal, gimbal_friction)  # noqa: E731
    k1 = f(x)
    k2 = f(axpy(h / 2, k1, x))
    k3 = f(axpy(h / 2, k2, x))
    k4 = f(axpy(h, k3, x))
    return jax.tree_util.tree_map(
        lambda xi, a, b_, c, d: xi + (h / 6) * (a + 2 * b_ + 2 * c + d), x, k1, k2, k3, k4)


def normalise_quat(x: PlantState) -> PlantState:
    w, a, b, c = x.quat
    n = jax.lax.rsqrt(w * w + a * a + b * b + c * c)
    return PlantState(x.pos, x.vel, (w * n, a * n, b * n, c * n), x.omega, x.rotor)


def state_to_vec(x: PlantState):
    """Flatten to a (..., 17) array [pos, vel, quat, omega, rotor]."""
    return jnp.stack([*x.pos, *x.vel, *x.quat, *x.omega, *x.rotor], axis=-1)


def vec_to_state(v) -> PlantState:
    c = [v[..., i] for i in range(STATE_SIZE)]
    return PlantState(tuple(c[0:3]), tuple(c[3:6]), tuple(c[6:10]), tuple(c[10:13]), tuple(c[13:17]))


def vector_field(p: VehicleParams, cmd, env: Env | None = None, gimbal: bool = False):
    """f(t, y) on flat numpy vectors, for scipy.integrate.solve_ivp references (unbatched, float64)."""
    env = Env.zero(jnp.float64) if env is None else env
    fn = jax.jit(lambda y: state_to_vec(derivative(p, vec_to_state(y), cmd, env, gimbal)))
    return lambda t, y: np.asarray(fn(jnp.asarray(y)))
