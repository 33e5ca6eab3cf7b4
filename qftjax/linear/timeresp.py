"""Step responses of batched transfer functions and of sampled feedback loops.

NumPy/SciPy throughout (no JAX compilation): these run on concrete coefficients in the
verifier, the design plots and the tuner's prefilter stage, where compiling a scan per batch
shape used to cost seconds per call in a fresh process. Inputs may be JAX-backed
:class:`~qftjax.linear.tf.TransferFunction` objects; outputs are NumPy arrays.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, cast

import numpy as np

from qftjax.errors import QFTInputError
from qftjax.linear import kernels as K

if TYPE_CHECKING:
    from qftjax.linear.margins import NpTF
    from qftjax.linear.tf import TransferFunction

STEP_TOL = 1e-3  # step-envelope tolerance, fraction of the final value (the verifier, the config check)


def _flat_ss(num, den):
    """Controllable canonical form of batched proper num/den, flattened over the batch:
    A (B, n, n), B (B, n), C (B, n), D (B,), and the batch shape."""
    A, Bv, C, D = K.companion(K.trim(num, np), K.trim(den, np), np)
    batch, n = A.shape[:-2], A.shape[-1]
    return (A.reshape(-1, n, n), Bv.reshape(-1, n), C.reshape(-1, n), D.reshape(-1)), batch


def _run_ss(Ad, Bd, C, D, u):
    """x+ = Ad x + Bd u_k, y_k = C x + D u_k for a batch of systems and one input sequence."""
    B, n = C.shape
    x = np.zeros((B, n))
    y = np.empty((B, u.size))
    AdT = np.swapaxes(Ad, -1, -2)
    for k, uk in enumerate(u):
        y[:, k] = np.einsum("bn,bn->b", C, x) + D * uk
        x = np.einsum("bn,bnm->bm", x, AdT) + Bd * uk
    return y


def step_response(sys: TransferFunction | NpTF, t_final_s: float, n_points: int = 1001):
    """Exact (ZOH-sampled) unit-step response of continuous rational TFs, batched.

    Returns ``(t, y)`` with ``y`` of shape batch + (n_points,). Delays shift the response by
    ``round(delay/dt)`` samples.
    """
    t = np.linspace(0.0, t_final_s, n_points)
    dt = t[1] - t[0]
    if sys.dt is not None:
        y = discrete_step(sys, n_points)
        return np.arange(n_points) * sys.dt, y
    num, den = K.trim(sys.num, np), K.trim(sys.den, np)
    if num.shape[-1] > den.shape[-1]:
        raise QFTInputError("step response system", f"numerator degree {num.shape[-1] - 1} > denominator degree "
                            f"{den.shape[-1] - 1}", "the transfer function must be proper (deg num <= deg den)")
    (A, Bv, C, D), batch = _flat_ss(num, den)
    n = A.shape[-1]
    if n == 0:
        y = np.broadcast_to(D[:, None], (D.shape[0], n_points)).reshape(batch + (n_points,))
    else:
        M = np.zeros((A.shape[0], n + 1, n + 1))
        M[:, :n, :n] = A * dt
        M[:, :n, n] = Bv * dt
        E = K.expm(M, np)
        y = _run_ss(E[:, :n, :n], E[:, :n, n], C, D, np.ones(n_points)).reshape(batch + (n_points,))
    d = np.round(np.asarray(sys.delay, float) / dt).astype(int)
    if np.any(d > 0):
        y = _delay_rows(y, d)
    return t, np.asarray(y)


def _delay_rows(y, d):
    y = np.array(y, copy=True)
    d = np.broadcast_to(d, y.shape[:-1])
    flat, dflat = y.reshape(-1, y.shape[-1]), d.reshape(-1)
    for i, k in enumerate(dflat):
        if k > 0:
            flat[i, k:] = flat[i, :-k].copy()
            flat[i, :k] = 0.0
    return flat.reshape(y.shape)


def discrete_step(sys: TransferFunction | NpTF, n_points: int) -> np.ndarray:
    num, den = K.trim(sys.num, np), K.trim(sys.den, np)
    if num.shape[-1] > den.shape[-1]:
        raise QFTInputError("discrete step system", f"numerator degree {num.shape[-1] - 1} > denominator degree "
                            f"{den.shape[-1] - 1}", "the transfer function must be proper (deg num <= deg den)")
    (A, Bv, C, D), batch = _flat_ss(num, den)
    y = _run_ss(A, Bv, C, D, np.ones(n_points)).reshape(batch + (n_points,))
    k = np.round(np.asarray(sys.delay, float) / sys.dt).astype(int)
    return _delay_rows(y, k) if np.any(k > 0) else y


def loop_step_response(F: TransferFunction | NpTF, G: TransferFunction | NpTF, P: TransferFunction | NpTF,
                       n_points: int, extra_delay_samples: int = 0):
    """Step response of a sampled loop: all three systems discrete with the same ``dt``.

    Closed loop r -> F -> (+) -> G -> z^-d -> P -> y (unity negative feedback), unit step r.
    ``P`` (batched over plants) must be strictly proper (a ZOH plant is) unless the total delay
    is at least one sample; ``extra_delay_samples`` adds a computation delay between controller
    and plant, plus ``round(P.delay/dt)`` samples of plant delay (the largest in the batch).
    Returns (t, y, u), y and u of shape P.batch_shape + (n_points,) (broadcast with F and G).
    """
    dt = cast(float, P.dt)  # a sampled loop: P is discrete
    d = int(extra_delay_samples + np.max(np.round(np.asarray(P.delay, float) / dt)))
    parts = []
    for s in (F, G, P):
        parts.append(_flat_ss(s.num, s.den))
    batch = np.broadcast_shapes(*(b for _, b in parts))
    nb = int(np.prod(batch)) if batch else 1

    def expand(ss):
        A, Bv, C, D = ss
        k = A.shape[0]
        if k == nb:
            return A, Bv, C, D
        return (np.broadcast_to(A, (nb,) + A.shape[1:]), np.broadcast_to(Bv, (nb,) + Bv.shape[1:]),
                np.broadcast_to(C, (nb,) + C.shape[1:]), np.broadcast_to(D, (nb,)))
    (Af, Bf, Cf, Df), (Ag, Bg, Cg, Dg), (Ap, Bp, Cp, _) = (expand(ss) for ss, _ in parts)
    xf, xg, xp = np.zeros(Cf.shape), np.zeros(Cg.shape), np.zeros(Cp.shape)
    buf = np.zeros((nb, d + 1))
    AfT, AgT, ApT = (np.swapaxes(a, -1, -2) for a in (Af, Ag, Ap))
    Y, U = np.empty((nb, n_points)), np.empty((nb, n_points))
    mv = lambda x, AT: np.einsum("bn,bnm->bm", x, AT)
    for k in range(n_points):
        y = np.einsum("bn,bn->b", Cp, xp)        # ZOH plant with the loop delay: no direct feed-through
        e = np.einsum("bn,bn->b", Cf, xf) + Df - y
        u = np.einsum("bn,bn->b", Cg, xg) + Dg * e
        buf[:, 1:] = buf[:, :-1].copy()
        buf[:, 0] = u
        xf = mv(xf, AfT) + Bf
        xg = mv(xg, AgT) + Bg * e[:, None]
        xp = mv(xp, ApT) + Bp * buf[:, d][:, None]
        Y[:, k], U[:, k] = y, u
    return np.arange(n_points) * dt, Y.reshape(batch + (n_points,)), U.reshape(batch + (n_points,))


def settle_horizon(T) -> float:
    """About five times the slowest time constant of T (s)."""
    p = K.roots(np.asarray(T.den, float), np)
    slow = np.min(np.abs(p.real[p.real < 0])) if np.any(p.real < 0) else 1.0
    return float(5.0 / slow)
