"""The discrete-time and polynomial kernels, each defined once for NumPy and JAX.

Every kernel takes an array namespace ``xp`` (``numpy`` or ``jax.numpy``); left out, it is
inferred from the arguments (``jax.numpy`` when any is a JAX array or tracer, else ``numpy``).
NumPy callers (the verifier, step responses, exports) run them without any XLA compilation; JAX
callers (the tuner, the flown controller) run the same code under ``jit``/``grad``/``vmap``.

Conventions: polynomials are coefficient arrays in descending powers on the last axis, with any
leading batch axes broadcasting; transfer functions are ``(num, den)`` pairs of such arrays.
Shapes are static: only :func:`trim` and :func:`roots`' fallback look at values (concrete
arrays only; tracers pass through ``trim`` unchanged).

Importing this module imports no JAX, so NumPy callers (the JAX-free config check) never load
JAX: ``jax.numpy`` is used only for JAX arguments (or ``xp=jax.numpy``), so only once JAX is loaded.
"""
from __future__ import annotations

import math
import sys

import numpy as np

from qftjax.errors import QFTInputError


# ----------------------------------------------------------------------------- namespace
def _jax():
    """The ``jax`` module when it is loaded (else None: no argument can be a JAX array)."""
    return sys.modules.get("jax")


def _jnp():
    import jax.numpy as jnp
    return jnp


def array_namespace(*arrays):
    """``jax.numpy`` when any argument is a JAX array (or tracer), else ``numpy``."""
    jax = _jax()
    if jax is None or not hasattr(jax, "Array"):
        return np
    return _jnp() if any(isinstance(a, jax.Array) for a in arrays) else np


def _ns(xp, *arrays):
    return array_namespace(*arrays) if xp is None else xp


def _float(a, xp):
    a = xp.asarray(a)
    return a if xp.issubdtype(a.dtype, xp.inexact) else a.astype(float)


def _is_traced(x) -> bool:
    jax = _jax()
    return jax is not None and hasattr(jax, "core") and isinstance(x, jax.core.Tracer)


def _pad_last(a, left: int, right: int, xp):
    if left == 0 and right == 0:
        return a
    return xp.pad(a, [(0, 0)] * (a.ndim - 1) + [(left, right)])


# ----------------------------------------------------------------------------- polynomials
def polyadd(a, b, xp=None):
    """Sum of batched polynomials (shorter one padded with leading zeros)."""
    xp = _ns(xp, a, b)
    a, b = _float(a, xp), _float(b, xp)
    n = max(a.shape[-1], b.shape[-1])
    return _pad_last(a, n - a.shape[-1], 0, xp) + _pad_last(b, n - b.shape[-1], 0, xp)


def polymul(a, b, xp=None):
    """Product (convolution) of batched polynomials."""
    xp = _ns(xp, a, b)
    a, b = _float(a, xp), _float(b, xp)
    na, nb = a.shape[-1], b.shape[-1]
    batch = np.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    out = xp.zeros(batch + (na + nb - 1,), dtype=xp.result_type(a, b))
    for i in range(na):
        out = out + _pad_last(a[..., i:i + 1] * b, i, na - 1 - i, xp)
    return out


def polypow(p, k: int, xp=None):
    """p(x)**k for an integer k >= 0."""
    xp = _ns(xp, p)
    out = xp.ones(1, dtype=_float(p, xp).dtype)
    for _ in range(k):
        out = polymul(out, p, xp)
    return out


def polyval(c, x, xp=None):
    """Horner evaluation of batched polynomials ``c`` at ``x`` (batch axes of c lead, then x's)."""
    xp = _ns(xp, c, x)
    c, x = xp.asarray(c), xp.asarray(x)
    acc = xp.zeros(np.broadcast_shapes(c.shape[:-1], x.shape), dtype=xp.result_type(c, x))
    if xp is np:   # in place: large (plants x frequencies) temporaries are slow
        for k in range(c.shape[-1]):
            np.multiply(acc, x, out=acc)
            acc += c[..., k]
        return acc
    for k in range(c.shape[-1]):
        acc = acc * x + c[..., k]
    return acc


def powers_of(x, n: int) -> np.ndarray:
    """NumPy: x**(n-1), ..., x, 1 (rows, descending) of the points x (F,), complex (n, F); the
    table :func:`polyval_grid` takes (build it once per grid, reuse it for many polynomials)."""
    x = np.asarray(x, complex).reshape(-1)
    V = np.empty((max(n, 1), x.size), complex)
    V[-1] = 1.0
    for k in range(V.shape[0] - 2, -1, -1):
        np.multiply(V[k + 1], x, out=V[k])
    return V


def polyval_grid(c, x, V=None) -> np.ndarray:
    """NumPy: batched real polynomials ``c`` (..., K) at points ``x`` (F,) shared by every member:
    (..., F) complex, as one product with the table of powers of x (``V``: :func:`powers_of`,
    optional). The same values as :func:`polyval` (Horner) up to rounding (both are sums of the
    terms c_k·x^k), two to four times faster on plants x frequencies arrays. ``np.einsum`` (its own
    loop, no multi-threaded BLAS, which stalls on busy machines) does the product."""
    c = np.asarray(c)
    x = np.asarray(x)
    K = c.shape[-1]
    if np.iscomplexobj(c) or x.ndim != 1 or K == 0:
        return polyval(c[..., None, :], x, np)
    if V is None or V.shape[0] < K:
        V = powers_of(x, K)
    Vr = V[V.shape[0] - K:].view(float)                  # (K, 2F): re, im interleaved
    flat = np.ascontiguousarray(c, float).reshape(-1, K)
    out = np.einsum("nk,kf->nf", flat, Vr)
    return out.view(complex).reshape(c.shape[:-1] + (x.size,))


def polydiv(num, den, xp=None):
    """(quotient, remainder) of batched polynomials by long division with static degrees
    (``den[..., 0] != 0``): quotient of length max(len(num) - len(den) + 1, 1), remainder of
    length len(den) - 1 (or ``num`` itself when deg num < deg den)."""
    xp = _ns(xp, num, den)
    num, den = _float(num, xp), _float(den, xp)
    nd = den.shape[-1]
    nq = num.shape[-1] - nd + 1
    if nq <= 0:
        return xp.zeros(num.shape[:-1] + (1,), num.dtype), num
    r = num
    q = []
    for i in range(nq):
        c = r[..., i] / den[..., 0]
        q.append(c)
        r = r - _pad_last(c[..., None] * den, i, r.shape[-1] - i - nd, xp)
    rem = r[..., nq:]
    if rem.shape[-1] == 0:
        rem = xp.zeros(r.shape[:-1] + (1,), r.dtype)
    return xp.stack(q, -1), rem


def trim(c, xp=None):
    """Drop leading coefficients that are zero for every batch member (concrete arrays; a
    tracer is returned unchanged). NumPy results are float."""
    if _is_traced(c):
        return c
    xp = _ns(xp, c)
    arr = np.asarray(c)
    nz = np.any(arr.reshape(-1, arr.shape[-1]) != 0, axis=0)
    idx = np.flatnonzero(nz)
    start = int(idx[0]) if idx.size else arr.shape[-1] - 1
    out = np.asarray(c, float) if xp is np else _jnp().asarray(c)
    return out[..., start:]


def degree(c) -> int:
    """Degree of a (batched) polynomial, leading zeros common to the batch removed (0 for the
    zero polynomial)."""
    c = np.asarray(c)
    nz = np.any(c.reshape(-1, c.shape[-1]) != 0, axis=0)
    idx = np.flatnonzero(nz)
    return int(c.shape[-1] - 1 - idx[0]) if idx.size else 0


def require_proper(num, den, field_name: str = "transfer function") -> None:
    """QFTInputError unless deg num <= deg den (:func:`degree`)."""
    n, d = degree(num), degree(den)
    if n > d:
        raise QFTInputError(field_name, f"numerator degree {n} > denominator degree {d}",
                            "the transfer function must be proper (deg num <= deg den)")


def check_coefficients(num, den, dt=None) -> None:
    """A concrete transfer function's coefficient checks (``TransferFunction``'s own, also run on
    NumPy coefficients without one): every coefficient finite, a denominator not identically
    zero, a sample time > 0 s (or None)."""
    num, den = np.asarray(num), np.asarray(den)
    if not (np.all(np.isfinite(num)) and np.all(np.isfinite(den))):
        raise QFTInputError("transfer function coefficients", (num.tolist(), den.tolist()),
                            "all coefficients must be finite numbers")
    if np.all(den == 0):
        raise QFTInputError("transfer function denominator", den.tolist(),
                            "the denominator must not be identically zero")
    if dt is not None and not (float(dt) > 0):
        raise QFTInputError("dt", dt, "sample time must be > 0 s (or None for continuous)")


def check_delay(delay) -> None:
    """A concrete delay (s, any shape): finite and >= 0."""
    d = np.asarray(delay, float)
    if np.any(d < 0) or not np.all(np.isfinite(d)):
        raise QFTInputError("delay", d.tolist(), "delay must be finite and >= 0 s")


def companion_matrix(p, xp=None):
    """Companion matrix (..., n, n) of batched polynomials p (..., n+1): first row -p[1:]/p[0],
    ones on the sub-diagonal; its eigenvalues are the roots of p."""
    xp = _ns(xp, p)
    p = _float(p, xp)
    n = p.shape[-1] - 1
    top = -p[..., 1:] / p[..., :1]
    lower = xp.concatenate([xp.eye(n - 1, dtype=top.dtype), xp.zeros((n - 1, 1), dtype=top.dtype)], -1)
    lower = xp.broadcast_to(lower, top.shape[:-1] + (n - 1, n))
    return xp.concatenate([top[..., None, :], lower], -2)


def roots(c, xp=None):
    """Polynomial roots (batch + (deg,), complex) as companion-matrix eigenvalues. NumPy rows
    whose leading coefficient is zero fall back to ``numpy.roots`` (NaN-padded)."""
    xp = _ns(xp, c)
    c = trim(_float(c, xp), xp)
    n = c.shape[-1] - 1
    batch = c.shape[:-1]
    if n == 0:
        return xp.zeros(batch + (0,), complex)
    if xp is np and np.any(c[..., 0] == 0):
        flat = c.reshape(-1, n + 1)
        out = np.full((flat.shape[0], n), np.nan + 0j)
        for i, row in enumerate(flat):
            r = np.roots(row)
            out[i, : r.size] = r
        return out.reshape(batch + (n,))
    return xp.linalg.eigvals(companion_matrix(c, xp))


def charpoly(A, xp=None):
    """det(zI - A) of a batch of square matrices by Faddeev-LeVerrier (differentiable)."""
    xp = _ns(xp, A)
    n = A.shape[-1]
    eye = xp.eye(n, dtype=A.dtype)
    coeffs = [xp.ones(A.shape[:-2], dtype=A.dtype)]
    M = xp.zeros_like(A)
    for k in range(1, n + 1):
        M = A @ M + coeffs[-1][..., None, None] * eye
        coeffs.append(-xp.trace(A @ M, axis1=-2, axis2=-1) / k)
    return xp.stack(coeffs, axis=-1)


def companion(num, den, xp=None):
    """Controllable canonical state space (A, B, C, D) of proper SISO num/den (batched):
    A (..., n, n), B (..., n, 1), C (..., 1, n), D (...), all with the common batch shape."""
    xp = _ns(xp, num, den)
    num, den = _float(num, xp), _float(den, xp)
    n = den.shape[-1] - 1
    if num.shape[-1] > n + 1:
        raise QFTInputError("transfer function", f"numerator degree {num.shape[-1] - 1} > {n}",
                            "the transfer function must be proper (deg num <= deg den)")
    batch = np.broadcast_shapes(num.shape[:-1], den.shape[:-1])
    num = xp.broadcast_to(_pad_last(num, n + 1 - num.shape[-1], 0, xp), batch + (n + 1,))
    den = xp.broadcast_to(den, batch + (n + 1,))
    lead = den[..., :1]
    num, den = num / lead, den / lead
    D = num[..., 0]
    C = (num[..., 1:] - D[..., None] * den[..., 1:])[..., None, :]
    A = companion_matrix(den, xp) if n else xp.zeros(batch + (0, 0), den.dtype)
    B = xp.concatenate([xp.ones((min(n, 1), 1), den.dtype), xp.zeros((max(n - 1, 0), 1), den.dtype)], 0)
    return A, xp.broadcast_to(B, batch + (n, 1)), C, D


def ss2tf(A, B, C, D, xp=None):
    """SISO state space to (num, den), batched, via det(zI - A + BC) identities (differentiable)."""
    xp = _ns(xp, A, B, C)
    den = charpoly(A, xp)
    num = charpoly(A - B @ C, xp) - den + xp.asarray(D)[..., None] * den
    return num, den


# ----------------------------------------------------------------------------- matrix exponential
def expm(M, xp=None, order: int = 14, theta: float = 0.5, max_squarings: int = 12):
    """Matrix exponential of a batch (..., n, n): Taylor series of ``order`` after scaling by
    2^-s so that ||M/2^s||_1 <= ``theta`` (truncation < 3e-17 relative), then s squarings,
    selected per matrix. NumPy: s unbounded. JAX: a small branch-free graph (s <= ``max_squarings``,
    exact to rounding for ||M||_1 <= theta·2^max_squarings), jit/grad friendly."""
    xp = _ns(xp, M)
    M = _float(M, xp)
    nrm = xp.max(xp.sum(xp.abs(M), -2), -1)
    s = xp.maximum(xp.ceil(xp.log2(xp.maximum(nrm, 1e-300) / theta)), 0)
    if xp is np:
        s = np.asarray(s)
        n_sq = int(s.max()) if s.size else 0
    else:
        s = _jnp().minimum(s, max_squarings)
        n_sq = max_squarings
    A = M / (2.0 ** s)[..., None, None]
    eye = xp.broadcast_to(xp.eye(M.shape[-1], dtype=M.dtype), M.shape)
    E, term = eye, eye
    for k in range(1, order + 1):
        term = term @ A / k
        E = E + term
    for j in range(n_sq):
        E = xp.where((s > j)[..., None, None], E @ E, E)
    return E


# ----------------------------------------------------------------------------- zero-order hold
def zoh_ss(num, den, dt: float, xp=None):
    """ZOH-sampled state space (Ad, Bd, C, D) of proper continuous num/den (leading den
    coefficient nonzero; deg den >= 1): [Ad Bd; 0 1] = expm([A B; 0 0]·dt)."""
    xp = _ns(xp, num, den)
    A, B, C, D = companion(num, den, xp)
    n = A.shape[-1]
    top = xp.concatenate([A * dt, B * dt], -1)
    M = xp.concatenate([top, xp.zeros(top.shape[:-2] + (1, n + 1), top.dtype)], -2)
    E = expm(M, xp)
    return E[..., :n, :n], E[..., :n, n:], C, D


def zoh(num, den, dt: float, xp=None):
    """ZOH equivalent (num_z, den_z), monic den_z of the same length, of batched proper
    continuous num/den (sample time ``dt`` s)."""
    xp = _ns(xp, num, den)
    num, den = trim(_float(num, xp), xp), trim(_float(den, xp), xp)
    n = den.shape[-1] - 1
    batch = np.broadcast_shapes(num.shape[:-1], den.shape[:-1])
    if n == 0:
        return xp.broadcast_to(num / den, batch + (1,)), xp.ones(batch + (1,))
    Ad, Bd, C, D = zoh_ss(num, den, dt, xp)
    return ss2tf(Ad, Bd, C, D, xp)


def zoh_freqresp(num, den, w, dt: float, delay_samples: int = 0, xp=None):
    """ZOH-equivalent response P_zoh(e^{jωT})·e^{-jωT·d} (batch + (F,)) of batched proper
    continuous num/den at ``w`` rad/s, from the sampled state space (differentiable)."""
    xp = _ns(xp, num, den, w)
    Ad, Bd, C, D = zoh_ss(num, den, dt, xp)
    n = Ad.shape[-1]
    batch = Ad.shape[:-2]
    z = xp.exp(1j * xp.asarray(w, float) * dt)
    zI = z[:, None, None] * xp.eye(n)
    X = xp.linalg.solve(zI - Ad[..., None, :, :], xp.broadcast_to(Bd[..., None, :, :], batch + (z.size, n, 1)) + 0j)
    H = xp.einsum("...n,...fn->...f", C[..., 0, :] + 0j, X[..., 0]) + D[..., None]
    return H * z ** (-delay_samples)


def d2c_zoh(num, den, dt: float):
    """Continuous (num, den) whose ZOH equivalent at ``dt`` is the discrete num/den (unbatched,
    NumPy/SciPy: matrix logarithm of the sampled state space)."""
    import scipy.linalg

    num, den = trim(np.asarray(num, float), np), trim(np.asarray(den, float), np)
    A, B, C, D = companion(num, den, np)
    n = A.shape[-1]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n:], M[n, n] = A, B, 1.0
    L = np.real(scipy.linalg.logm(M)) / dt
    nc, dc = ss2tf(L[:n, :n], L[:n, n:], C, D, np)
    return trim(nc, np), trim(dc, np)


# ----------------------------------------------------------------------------- Tustin (bilinear)
def tustin_constant(dt: float, prewarp_rad_s=None, field: str = "loop.prewarp_rad_s", xp=None):
    """c of the bilinear map s = c·(z-1)/(z+1): 2/dt when ``prewarp_rad_s`` is None (plain
    Tustin), else ω_p/tan(ω_p·dt/2) (continuous and discrete responses agree at ω_p). A concrete
    prewarp must satisfy 0 < ω_p < π/dt (QFTInputError naming ``field`` otherwise); a traced one is
    trusted (validated where it was built)."""
    if prewarp_rad_s is None:
        return 2.0 / dt
    if not _is_traced(prewarp_rad_s):
        v = np.asarray(prewarp_rad_s, float)
        nyq = math.pi / dt
        if not (v.ndim == 0 and np.isfinite(v) and 0 < float(v) < nyq):
            raise QFTInputError(field, np.asarray(prewarp_rad_s).tolist(),
                                f"a frequency > 0 rad/s below Nyquist ({nyq:g} rad/s), or None for plain Tustin")
    xp = _ns(xp, prewarp_rad_s)
    w = _float(prewarp_rad_s, xp)
    return w / xp.tan(w * dt / 2.0)


def tustin_warp(w, dt: float, prewarp_rad_s=None, xp=None):
    """Continuous frequency c·tan(ωT/2) at which the Tustin image evaluated at e^{jωT} equals
    the continuous system (rad/s)."""
    xp = _ns(xp, w, prewarp_rad_s)
    return tustin_constant(dt, prewarp_rad_s, xp=xp) * xp.tan(xp.asarray(w) * dt / 2.0)


def bilinear(num, den, c, inverse: bool = False, xp=None):
    """Substitute s = c(z-1)/(z+1) (``inverse``: z = (1+s/c)/(1-s/c)) into batched num/den and
    clear the common factor; both results have length max(len(num), len(den)). ``c`` may be traced."""
    xp = _ns(xp, num, den, c)
    num, den = _float(num, xp), _float(den, xp)
    n = max(num.shape[-1], den.shape[-1]) - 1
    num = _pad_last(num, n + 1 - num.shape[-1], 0, xp)
    den = _pad_last(den, n + 1 - den.shape[-1], 0, xp)
    one = xp.ones((), dtype=num.dtype)
    if not inverse:
        a, b = xp.stack([c * one, -c * one]), xp.stack([one, one])          # c(z-1), (z+1)
    else:
        a, b = xp.stack([one / c, one]), xp.stack([-one / c, one])          # (1+s/c), (1-s/c)
    # row k: the image of x^(n-k) times the common factor (z+1)^n (or (1-s/c)^n)
    B = xp.stack([polymul(polypow(a, n - k, xp), polypow(b, k, xp), xp) for k in range(n + 1)])
    return num @ B, den @ B


def tustin(num, den, dt: float, prewarp_rad_s=None, field: str = "loop.prewarp_rad_s", xp=None):
    """Tustin image (num_z, den_z) of continuous num/den, normalised to den_z[..., 0] == 1, both
    of length max(len(num), len(den)) (``prewarp_rad_s``: see :func:`tustin_constant`)."""
    xp = _ns(xp, num, den, prewarp_rad_s)
    nz, dz = bilinear(num, den, tustin_constant(dt, prewarp_rad_s, field, xp), False, xp)
    lead = dz[..., :1]
    return nz / lead, dz / lead


# ----------------------------------------------------------------------------- derivative filter
def derivative_filter(num, den, wf, filter_mode: str = "derivative", xp=None):
    """Continuous controller as flown, (num, den), for an improper num/den (m = deg num - deg den
    > 0, from the static shapes; proper controllers pass through) with the first-order low-pass
    F(s) = ω_f/(s + ω_f) at ``wf`` rad/s:

    * ``"derivative"``: only the polynomial part q(s) = Σ q_i s^i is filtered,
      C = r/den + Σ q_i s^i F^i, over the common denominator den·(s + ω_f)^m;
    * ``"error"``: the whole error is filtered, C = (num/den)·F^m.
    """
    xp = _ns(xp, num, den, wf)
    num, den = _float(num, xp), _float(den, xp)
    m = num.shape[-1] - den.shape[-1]
    if m <= 0:
        return num, den
    filt = xp.stack([xp.ones((), dtype=den.dtype), wf * xp.ones((), dtype=den.dtype)])   # s + wf
    fm = polypow(filt, m, xp)
    if filter_mode == "error":
        return num * wf ** m, polymul(den, fm, xp)
    if filter_mode != "derivative":
        raise QFTInputError("loop.filter_mode", filter_mode, "'derivative' or 'error'")
    q, r = polydiv(num, den, xp)
    acc = polymul(r, fm, xp)
    for i in range(m + 1):   # q_i s^i (wf/(s+wf))^i = q_i s^i wf^i (s+wf)^(m-i) / (s+wf)^m
        term = polymul(_pad_last(xp.ones(1, dtype=den.dtype), 0, i, xp), polypow(filt, m - i, xp), xp)
        acc = polyadd(acc, polymul(q[..., m - i:m - i + 1] * wf ** i, polymul(term, den, xp), xp), xp)
    return acc, polymul(den, fm, xp)


__all__ = ["array_namespace", "polyadd", "polymul", "polypow", "polyval", "polydiv", "trim", "companion_matrix",
           "roots", "charpoly", "companion", "ss2tf", "expm", "zoh_ss", "zoh", "zoh_freqresp", "d2c_zoh",
           "tustin_constant", "tustin_warp", "bilinear", "tustin", "derivative_filter"]
