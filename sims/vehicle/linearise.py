"""Hover linearisation by automatic differentiation, reduced to per-axis transfer functions.

Inputs u = (thrust N, tau_x, tau_y, tau_z N m) *commands* through the mixer (so the motor lag
is included); outputs roll, pitch, yaw (rad) and altitude z (m). ``jax.jacfwd`` of the 17-state
model at hover gives (A, B, C); each SISO channel is reduced to its minimal realisation by
orthogonal Krylov (Arnoldi) projections - controllable, then observable subspace - before
conversion to a transfer function, so no pole-zero cancellation by root matching is needed.
For the ideal model the pitch channel is exactly 1/(Iyy s^2 (tau_m s + 1)).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy import signal

from .dynamics import Env, derivative, euler_from_quat, hover_state, state_to_vec, vec_to_state
from .mixer import mix_unclipped
from .params import GRAVITY, VehicleParams

AXES = ("roll", "pitch", "yaw", "altitude")
_OUT = {"roll": 0, "pitch": 1, "yaw": 2, "altitude": 3}
_IN = {"roll": 1, "pitch": 2, "yaw": 3, "altitude": 0}


def _f(p: VehicleParams, y, u):
    cmd = mix_unclipped(p, p.mass * GRAVITY + u[0], (u[1], u[2], u[3]))
    z = jnp.zeros((), y.dtype)
    env = Env((z, z, z), (z, z, z), (z, z, z), (z, z, z), (z, z, z))
    return state_to_vec(derivative(p, vec_to_state(y), cmd, env))


def _h(y):
    x = vec_to_state(y)
    return jnp.stack([*euler_from_quat(x.quat), x.pos[2]])


@jax.jit
def hover_jacobians(p: VehicleParams):
    """(A (17,17), B (17,4), C (4,17)) at level hover; vmap over a batch of params."""
    p = p.astype(jnp.float64)
    y0 = state_to_vec(hover_state(p, dtype=jnp.float64))
    u0 = jnp.zeros(4)
    A = jax.jacfwd(_f, argnums=1)(p, y0, u0)
    B = jax.jacfwd(_f, argnums=2)(p, y0, u0)
    C = jax.jacfwd(_h)(y0)
    return A, B, C


def _krylov_basis(A, b, tol):
    """Orthonormal basis of span{b, Ab, A^2 b, ...} (Arnoldi with re-orthogonalisation)."""
    n = A.shape[0]
    V = []
    v = b / np.linalg.norm(b)
    scale = max(np.linalg.norm(A, 2), 1.0)
    for _ in range(n):
        for _ in range(2):
            for q in V:
                v = v - (q @ v) * q
        nv = np.linalg.norm(v)
        if V and nv < tol * scale:
            break
        V.append(v / nv)
        v = A @ V[-1]
    return np.array(V).T


def minimal_siso(A, b, c, tol=1e-9):
    """Minimal realisation (Ar, br, cr) of the SISO system (A, b, c)."""
    Vc = _krylov_basis(A, b, tol)
    Ac, bc, cc = Vc.T @ A @ Vc, Vc.T @ b, c @ Vc
    Vo = _krylov_basis(Ac.T, cc, tol)
    return Vo.T @ Ac @ Vo, Vo.T @ bc, cc @ Vo


def _tf_coeffs(A, b, c):
    num, den = signal.ss2tf(A, b[:, None], c[None, :], np.zeros((1, 1)))
    num = np.atleast_1d(np.squeeze(num))
    # drop leading numerator coefficients that are round-off
    k = 0
    while k < len(num) - 1 and abs(num[k]) < 1e-12 * np.max(np.abs(num)):
        k += 1
    den = np.where(np.abs(den) < 1e-12 * np.max(np.abs(den)), 0.0, den)
    return num[k:], den


def axis_coefficients(p: VehicleParams, tol: float = 1e-9) -> dict:
    """{axis: (num, den)} numpy coefficients (descending powers) for one unbatched plant."""
    A, B, C = (np.asarray(m) for m in hover_jacobians(p))
    out = {}
    for ax in AXES:
        Ar, br, cr = minimal_siso(A, B[:, _IN[ax]], C[_OUT[ax]], tol)
        out[ax] = _tf_coeffs(Ar, br, cr)
    return out


def axis_transfer_functions(p: VehicleParams, tol: float = 1e-9) -> dict:
    """{axis: qftjax.linear.tf.TransferFunction}; for batched params, leading batch axis on num/den.

    roll/pitch/yaw: torque command (N m) -> angle (rad); altitude: thrust command (N) -> z (m).
    """
    from qftjax.linear.tf import TransferFunction
    n = p.batch_size
    plants = [p] if n is None else [p.index(i) for i in range(n)]
    coeffs = [axis_coefficients(q, tol) for q in plants]
    out = {}
    for ax in AXES:
        nums = [c[ax][0] for c in coeffs]
        dens = [c[ax][1] for c in coeffs]
        ln, ld = max(map(len, nums)), max(map(len, dens))
        num = np.array([np.pad(x, (ln - len(x), 0)) for x in nums])     # one zero-padded row per plant
        den = np.array([np.pad(x, (ld - len(x), 0)) for x in dens])
        out[ax] = TransferFunction(num[0], den[0]) if n is None else TransferFunction(num, den)
    return out
