"""Transfer functions as JAX pytrees.

A :class:`TransferFunction` holds numerator and denominator coefficients in descending powers
of ``s`` (continuous, ``dt is None``) or ``z`` (discrete, sample time ``dt`` in s), an optional pure
time delay (s), and an optional leading batch shape shared by ``num`` and ``den`` (one transfer
function per plant). Everything numeric is a leaf, so ``jit``, ``vmap`` and ``grad`` pass through.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import QFTInputError


def _is_concrete(x) -> bool:
    return isinstance(x, (list, tuple, int, float, np.ndarray, np.generic)) or (
        isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer)
    )


def _as_coeffs(x) -> jax.Array:
    if isinstance(x, jax.Array):
        x = x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(float)
        return jnp.atleast_1d(x)
    return jnp.atleast_1d(jnp.asarray(np.asarray(x, dtype=float)))


@dataclass(frozen=True)
class TransferFunction:
    """num(s)/den(s) · exp(-s·delay); coefficients in descending powers, batch on leading axes."""

    num: jax.Array
    den: jax.Array
    delay: jax.Array = 0.0
    dt: float | None = field(default=None, metadata=dict(static=True))

    def __post_init__(self):
        if not (_is_concrete(self.num) and _is_concrete(self.den)):
            return  # inside a transformation: trust the structure
        num, den = _as_coeffs(self.num), _as_coeffs(self.den)
        if not (np.all(np.isfinite(np.asarray(num))) and np.all(np.isfinite(np.asarray(den)))):
            raise QFTInputError("transfer function coefficients", (np.asarray(num).tolist(),
                                np.asarray(den).tolist()), "all coefficients must be finite numbers")
        if np.all(np.asarray(den) == 0):
            raise QFTInputError("transfer function denominator", np.asarray(den).tolist(),
                                "the denominator must not be identically zero")
        if self.dt is not None and not (float(self.dt) > 0):
            raise QFTInputError("dt", self.dt, "sample time must be > 0 s (or None for continuous)")
        object.__setattr__(self, "num", num)
        object.__setattr__(self, "den", den)
        if _is_concrete(self.delay):
            d = jnp.asarray(self.delay, dtype=float)
            if np.any(np.asarray(d) < 0) or not np.all(np.isfinite(np.asarray(d))):
                raise QFTInputError("delay", np.asarray(d).tolist(), "delay must be finite and >= 0 s")
            object.__setattr__(self, "delay", d)

    # ----------------------------------------------------------------- basic properties
    @property
    def batch_shape(self) -> tuple[int, ...]:
        return jnp.broadcast_shapes(jnp.shape(self.num)[:-1], jnp.shape(self.den)[:-1])

    @property
    def is_discrete(self) -> bool:
        return self.dt is not None

    def degrees(self) -> tuple[int, int]:
        """(numerator degree, denominator degree), leading zeros common to the batch removed."""
        return _degree(self.num), _degree(self.den)

    def is_proper(self) -> bool:
        n, d = self.degrees()
        return n <= d

    def require_proper(self, field_name: str = "transfer function") -> "TransferFunction":
        n, d = self.degrees()
        if n > d:
            raise QFTInputError(field_name, f"numerator degree {n} > denominator degree {d}",
                                "the transfer function must be proper (deg num <= deg den)")
        return self

    def trimmed(self) -> "TransferFunction":
        """Drop leading coefficients that are zero for every batch member."""
        return TransferFunction(_trim(self.num), _trim(self.den), self.delay, self.dt)

    def __getitem__(self, idx) -> "TransferFunction":
        """Select batch members (index on the leading axes)."""
        delay = self.delay
        if jnp.ndim(delay) > 0:
            delay = delay[idx]
        shape = self.batch_shape
        num = jnp.broadcast_to(self.num, shape + self.num.shape[-1:])[idx]
        den = jnp.broadcast_to(self.den, shape + self.den.shape[-1:])[idx]
        return TransferFunction(num, den, delay, self.dt)

    # ----------------------------------------------------------------- evaluation
    def __call__(self, x):
        """Evaluate at complex ``s`` (or ``z``); batch axes of the TF lead, then ``x``'s axes."""
        x = jnp.asarray(x)
        num = self.num.reshape(self.num.shape[:-1] + (1,) * x.ndim + self.num.shape[-1:])
        den = self.den.reshape(self.den.shape[:-1] + (1,) * x.ndim + self.den.shape[-1:])
        val = horner(num, x) / horner(den, x)
        delay = jnp.asarray(self.delay)
        d = delay.reshape(delay.shape + (1,) * x.ndim)
        # continuous: e^{-s·τ}; discrete: z^{-τ/dt}
        val = val * (jnp.exp(-x * d) if self.dt is None else jnp.exp(-jnp.log(x) * d / self.dt))
        return val

    def freqresp(self, w_rad_s) -> jax.Array:
        """Complex frequency response at angular frequencies ``w_rad_s`` (rad/s)."""
        w = jnp.asarray(w_rad_s, dtype=float)
        if self.dt is None:
            return self(1j * w)
        return self(jnp.exp(1j * w * self.dt))

    def dc_gain(self) -> jax.Array:
        x = 0.0 if self.dt is None else 1.0
        n = horner(self.num, jnp.asarray(x))
        d = horner(self.den, jnp.asarray(x))
        return jnp.where(d == 0, jnp.inf * jnp.sign(jnp.where(n == 0, 1.0, n)), n / jnp.where(d == 0, 1.0, d))

    def hf_gain(self) -> jax.Array:
        """High-frequency gain k_hf = lim s^r·G(s), r the relative degree (continuous)."""
        num, den = _trim(self.num), _trim(self.den)
        return num[..., 0] / den[..., 0]

    def poles(self) -> np.ndarray:
        """Roots of the denominator, shape batch + (deg,) (complex)."""
        return roots(self.den)

    def zeros(self) -> np.ndarray:
        """Roots of the numerator, shape batch + (deg,) (complex)."""
        return roots(self.num)

    # ----------------------------------------------------------------- algebra
    def _coerce(self, other) -> "TransferFunction":
        if isinstance(other, TransferFunction):
            if other.dt != self.dt:
                raise QFTInputError("dt", (self.dt, other.dt), "cannot combine systems with different sample times")
            return other
        return TransferFunction(jnp.atleast_1d(jnp.asarray(other, dtype=float)), jnp.ones(1), 0.0, self.dt)

    def series(self, other) -> "TransferFunction":
        o = self._coerce(other)
        return TransferFunction(polymul(self.num, o.num), polymul(self.den, o.den),
                                jnp.asarray(self.delay) + jnp.asarray(o.delay), self.dt)

    __mul__ = series

    def __rmul__(self, other):
        return self._coerce(other).series(self)

    def parallel(self, other) -> "TransferFunction":
        o = self._coerce(other)
        _require_same_delay(self, o)
        return TransferFunction(polyadd(polymul(self.num, o.den), polymul(o.num, self.den)),
                                polymul(self.den, o.den), self.delay, self.dt)

    __add__ = parallel

    def __radd__(self, other):
        return self._coerce(other).parallel(self)

    def __neg__(self):
        return TransferFunction(-self.num, self.den, self.delay, self.dt)

    def __sub__(self, other):
        return self.parallel(-self._coerce(other))

    def inverse(self) -> "TransferFunction":
        return TransferFunction(self.den, self.num, -jnp.asarray(self.delay), self.dt)

    def feedback(self, other=1.0, sign: int = -1) -> "TransferFunction":
        """Closed loop self/(1 - sign·self·other) (negative feedback by default)."""
        o = self._coerce(other)
        if not (np.all(np.asarray(o.delay) == 0) and np.all(np.asarray(self.delay) == 0)):
            raise QFTInputError("delay", "nonzero", "feedback of systems with a pure delay has no "
                                "rational form; evaluate L/(1+L) on the frequency response instead")
        num = polymul(self.num, o.den)
        den = polyadd(polymul(self.den, o.den), -sign * polymul(self.num, o.num))
        return TransferFunction(num, den, 0.0, self.dt)

    # ----------------------------------------------------------------- discretisation
    def c2d(self, dt: float, method: str = "tustin", prewarp_rad_s: float | None = None) -> "TransferFunction":
        """Discretise with sample time ``dt`` (s) by ``"tustin"`` (optionally prewarped at
        ``prewarp_rad_s``) or ``"zoh"``. A delay is carried as ``delay`` (exact for integer samples
        in time responses: :func:`qftjax.linear.timeresp` uses ``round(delay/dt)`` samples)."""
        if self.dt is not None:
            raise QFTInputError("c2d", self.dt, "system is already discrete")
        if not (dt > 0):
            raise QFTInputError("dt", dt, "sample time must be > 0 s")
        if method == "tustin":
            c = 2.0 / dt if prewarp_rad_s is None else prewarp_rad_s / np.tan(prewarp_rad_s * dt / 2.0)
            num, den = _bilinear(self.num, self.den, c, inverse=False)
        elif method == "zoh":
            self.require_proper("c2d(zoh)")
            num, den = _zoh(self.trimmed(), dt)
        else:
            raise QFTInputError("method", method, "allowed: 'tustin', 'zoh'")
        lead = den[..., :1]
        return TransferFunction(num / lead, den / lead, self.delay, float(dt))

    def d2c(self, method: str = "tustin", prewarp_rad_s: float | None = None) -> "TransferFunction":
        """Inverse of :meth:`c2d` (``"tustin"`` in JAX, ``"zoh"`` via the matrix logarithm)."""
        if self.dt is None:
            raise QFTInputError("d2c", None, "system is already continuous")
        dt = self.dt
        if method == "tustin":
            c = 2.0 / dt if prewarp_rad_s is None else prewarp_rad_s / np.tan(prewarp_rad_s * dt / 2.0)
            num, den = _bilinear(self.num, self.den, c, inverse=True)
            t = TransferFunction(num, den, self.delay, None).trimmed()
        elif method == "zoh":
            t = _d2c_zoh(self, dt)
        else:
            raise QFTInputError("method", method, "allowed: 'tustin', 'zoh'")
        lead = t.den[..., :1]
        return TransferFunction(t.num / lead, t.den / lead, self.delay, None)

    # ----------------------------------------------------------------- conversions
    def to_scipy(self):
        import scipy.signal as sig

        _require_unbatched(self)
        num, den = np.asarray(_trim(self.num)), np.asarray(_trim(self.den))
        return sig.TransferFunction(num, den) if self.dt is None else sig.TransferFunction(num, den, dt=self.dt)

    @classmethod
    def from_scipy(cls, sys) -> "TransferFunction":
        import scipy.signal as sig

        if not isinstance(sys, sig.TransferFunction):
            sys = sys.to_tf()
        return cls(np.asarray(sys.num, float), np.asarray(sys.den, float), 0.0, sys.dt)

    def to_control(self):
        import control

        _require_unbatched(self)
        num, den = np.asarray(_trim(self.num)), np.asarray(_trim(self.den))
        dt = 0 if self.dt is None else self.dt
        return control.tf(num, den, dt)

    @classmethod
    def from_control(cls, sys) -> "TransferFunction":
        import control

        sys = control.tf(sys)
        if sys.ninputs != 1 or sys.noutputs != 1:
            raise QFTInputError("system", f"{sys.noutputs}x{sys.ninputs}", "only SISO systems are supported")
        dt = None if not sys.dt else float(sys.dt)
        return cls(np.asarray(sys.num[0][0], float), np.asarray(sys.den[0][0], float), 0.0, dt)

    def __repr__(self):
        kind = "continuous" if self.dt is None else f"dt={self.dt}"
        return f"TransferFunction(num={np.asarray(self.num).tolist()}, den={np.asarray(self.den).tolist()}, {kind})"


jax.tree_util.register_dataclass(TransferFunction, data_fields=["num", "den", "delay"], meta_fields=["dt"])


def tf(num, den, delay: float = 0.0, dt: float | None = None) -> TransferFunction:
    """Shorthand constructor."""
    return TransferFunction(num, den, delay, dt)


def zpk(zeros, poles, gain, dt: float | None = None) -> TransferFunction:
    """Transfer function from zeros, poles and gain."""
    num = np.real_if_close(np.poly(np.asarray(zeros, complex))) * gain if len(zeros) else np.array([gain], float)
    den = np.real_if_close(np.poly(np.asarray(poles, complex))) if len(poles) else np.array([1.0])
    return TransferFunction(np.real(num), np.real(den), 0.0, dt)


# --------------------------------------------------------------------- polynomial kernels
def horner(coeffs: jax.Array, x: jax.Array) -> jax.Array:
    """Evaluate batched polynomials (descending, last axis) at ``x`` (broadcasting)."""
    acc = jnp.zeros(jnp.broadcast_shapes(coeffs.shape[:-1], jnp.shape(x)), dtype=jnp.result_type(coeffs, x))
    for k in range(coeffs.shape[-1]):
        acc = acc * x + coeffs[..., k]
    return acc


def polymul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Product of batched polynomials (descending, last axis)."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    na, nb = a.shape[-1], b.shape[-1]
    batch = jnp.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    out = jnp.zeros(batch + (na + nb - 1,), dtype=jnp.result_type(a, b))
    for i in range(na):
        out = out.at[..., i:i + nb].add(a[..., i:i + 1] * b)
    return out


def polyadd(a: jax.Array, b: jax.Array) -> jax.Array:
    a, b = jnp.asarray(a), jnp.asarray(b)
    n = max(a.shape[-1], b.shape[-1])
    a = jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(n - a.shape[-1], 0)])
    b = jnp.pad(b, [(0, 0)] * (b.ndim - 1) + [(n - b.shape[-1], 0)])
    return a + b


def _degree(c) -> int:
    c = np.asarray(c)
    nz = np.any(c.reshape(-1, c.shape[-1]) != 0, axis=0)
    idx = np.flatnonzero(nz)
    return int(c.shape[-1] - 1 - idx[0]) if idx.size else 0


def trim_np(c) -> np.ndarray:
    """Drop leading coefficients that are zero for every batch member (NumPy, float)."""
    c = np.asarray(c, float)
    nz = np.any(c.reshape(-1, c.shape[-1]) != 0, axis=0)
    idx = np.flatnonzero(nz)
    start = int(idx[0]) if idx.size else c.shape[-1] - 1
    return c[..., start:]


def _trim(c):
    """Remove leading coefficients that are zero for all batch members (concrete arrays only)."""
    if isinstance(c, jax.core.Tracer):
        return c
    arr = np.asarray(c)
    nz = np.any(arr.reshape(-1, arr.shape[-1]) != 0, axis=0)
    idx = np.flatnonzero(nz)
    start = int(idx[0]) if idx.size else arr.shape[-1] - 1
    return jnp.asarray(c)[..., start:]


def roots(c) -> np.ndarray:
    """Polynomial roots via companion-matrix eigenvalues, batched; shape batch + (deg,)."""
    c = trim_np(c)
    n = c.shape[-1] - 1
    batch = c.shape[:-1]
    if n == 0:
        return np.zeros(batch + (0,), complex)
    flat = c.reshape(-1, n + 1)
    if np.any(flat[:, 0] == 0):
        out = np.full((flat.shape[0], n), np.nan + 0j)
        for i, row in enumerate(flat):
            r = np.roots(row)
            out[i, : r.size] = r
        return out.reshape(batch + (n,))
    comp = np.zeros((flat.shape[0], n, n))
    comp[:, 0, :] = -flat[:, 1:] / flat[:, :1]
    comp[:, np.arange(1, n), np.arange(n - 1)] = 1.0
    return np.linalg.eigvals(comp).reshape(batch + (n,))


def _bilinear(num, den, c, inverse: bool):
    """Substitute s = c(z-1)/(z+1) (or its inverse z = (1+s/c)/(1-s/c)) into num/den."""
    num, den = jnp.asarray(num), jnp.asarray(den)
    n = max(num.shape[-1], den.shape[-1]) - 1
    num = polyadd(jnp.zeros(n + 1), num)
    den = polyadd(jnp.zeros(n + 1), den)
    # basis[k] = polynomial of x^(n-k) after substitution, times the common factor
    if not inverse:
        a, b = np.array([c, -c]), np.array([1.0, 1.0])  # c(z-1), (z+1)
    else:
        a, b = np.array([1.0 / c, 1.0]), np.array([-1.0 / c, 1.0])  # (1+s/c), (1-s/c)
    basis = []
    for k in range(n + 1):
        p = np.array([1.0])
        for _ in range(n - k):
            p = np.convolve(p, a)
        for _ in range(k):
            p = np.convolve(p, b)
        basis.append(p)
    B = jnp.asarray(np.stack(basis))  # (n+1, n+1)
    return num @ B, den @ B


def companion_ss(num, den):
    """Controllable canonical state space of a proper SISO TF (unbatched or batched)."""
    num, den = jnp.asarray(num), jnp.asarray(den)
    n = den.shape[-1] - 1
    num = polyadd(jnp.zeros(n + 1), num)
    lead = den[..., :1]
    den, num = den / lead, num / lead
    D = num[..., 0]
    Cfull = num[..., 1:] - D[..., None] * den[..., 1:]
    batch = den.shape[:-1]
    A = jnp.zeros(batch + (n, n))
    A = A.at[..., 0, :].set(-den[..., 1:])
    if n > 1:
        A = A.at[..., jnp.arange(1, n), jnp.arange(n - 1)].set(1.0)
    B = jnp.zeros(batch + (n, 1)).at[..., 0, 0].set(1.0)
    C = Cfull[..., None, :]
    return A, B, C, D


def charpoly(A: jax.Array) -> jax.Array:
    """Characteristic polynomial coefficients det(zI - A) by Faddeev-LeVerrier (differentiable)."""
    n = A.shape[-1]
    eye = jnp.eye(n, dtype=A.dtype)
    coeffs = [jnp.ones(A.shape[:-2], dtype=A.dtype)]
    M = jnp.zeros_like(A)
    for k in range(1, n + 1):
        M = A @ M + coeffs[-1][..., None, None] * eye
        ck = -jnp.trace(A @ M, axis1=-2, axis2=-1) / k
        coeffs.append(ck)
    return jnp.stack(coeffs, axis=-1)


def ss2tf(A, B, C, D):
    """SISO state space to (num, den), batched, via det identities (differentiable)."""
    den = charpoly(A)
    num = charpoly(A - B @ C) - den + D[..., None] * den
    return num, den


def _zoh(sys: TransferFunction, dt: float):
    n = sys.den.shape[-1] - 1
    if n == 0:
        return sys.num / sys.den, jnp.ones_like(sys.den)
    A, B, C, D = companion_ss(sys.num, sys.den)
    batch = A.shape[:-2]
    M = jnp.zeros(batch + (n + 1, n + 1))
    M = M.at[..., :n, :n].set(A * dt).at[..., :n, n:].set(B * dt)
    E = jax.scipy.linalg.expm(M) if not batch else jax.vmap(jax.scipy.linalg.expm)(M.reshape((-1, n + 1, n + 1))).reshape(M.shape)
    Ad, Bd = E[..., :n, :n], E[..., :n, n:]
    return ss2tf(Ad, Bd, C, D)


def _d2c_zoh(sys: TransferFunction, dt: float) -> TransferFunction:
    import scipy.linalg

    _require_unbatched(sys)
    t = sys.trimmed()
    n = t.den.shape[-1] - 1
    A, B, C, D = (np.asarray(x) for x in companion_ss(t.num, t.den))
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n:], M[n, n] = A, B, 1.0
    L = np.real(scipy.linalg.logm(M)) / dt
    num, den = ss2tf(jnp.asarray(L[:n, :n]), jnp.asarray(L[:n, n:]), jnp.asarray(C), jnp.asarray(D))
    return TransferFunction(num, den, 0.0, None).trimmed()


def _require_unbatched(sys: TransferFunction):
    if sys.batch_shape != ():
        raise QFTInputError("system", f"batch shape {sys.batch_shape}", "select one member first, e.g. sys[0]")


def _require_same_delay(a: TransferFunction, b: TransferFunction):
    if not np.allclose(np.asarray(a.delay), np.asarray(b.delay)):
        raise QFTInputError("delay", (np.asarray(a.delay).tolist(), np.asarray(b.delay).tolist()),
                            "parallel connection needs equal delays")


__all__ = ["TransferFunction", "tf", "zpk", "horner", "polymul", "polyadd", "roots", "charpoly", "ss2tf", "companion_ss"]
