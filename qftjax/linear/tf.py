"""Transfer functions as JAX pytrees.

A :class:`TransferFunction` holds numerator and denominator coefficients in descending powers
of ``s`` (continuous, ``dt is None``) or ``z`` (discrete, sample time ``dt`` in s), an optional pure
time delay (s), and an optional leading batch shape shared by ``num`` and ``den`` (one transfer
function per plant). Everything numeric is a leaf, so ``jit``, ``vmap`` and ``grad`` pass through.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, cast

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import QFTInputError
from qftjax.linear import kernels as K

if TYPE_CHECKING:
    from qftjax.arrays import ArrayLike, NDArray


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
    """num(s)/den(s) · exp(-s·delay); coefficients in descending powers, batch on leading axes.

    ``num``: ``(*batch, k_num)``, ``den``: ``(*batch, k_den)``, ``delay``: ``()`` or ``batch`` (s).
    The constructor accepts array-likes; ``__post_init__`` converts concrete values to float
    ``jax.Array`` (under a transformation the leaves are tracers, and ``delay`` may stay as given).
    """

    num: jax.Array
    den: jax.Array
    delay: ArrayLike = 0.0
    dt: float | None = field(default=None, metadata=dict(static=True))

    if TYPE_CHECKING:
        # The generated __init__ takes what __post_init__ converts: any array-like coefficients.
        def __init__(self, num: ArrayLike, den: ArrayLike, delay: ArrayLike = 0.0,
                     dt: float | None = None) -> None: ...

    def __post_init__(self):
        if not (_is_concrete(self.num) and _is_concrete(self.den)):
            return  # inside a transformation: trust the structure
        num, den = _as_coeffs(self.num), _as_coeffs(self.den)
        K.check_coefficients(np.asarray(num), np.asarray(den), self.dt)
        object.__setattr__(self, "num", num)
        object.__setattr__(self, "den", den)
        if _is_concrete(self.delay):
            d = jnp.asarray(self.delay, dtype=float)
            K.check_delay(np.asarray(d))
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
        return K.degree(self.num), K.degree(self.den)

    def is_proper(self) -> bool:
        n, d = self.degrees()
        return n <= d

    def require_proper(self, field_name: str = "transfer function") -> "TransferFunction":
        K.require_proper(self.num, self.den, field_name)
        return self

    def trimmed(self) -> "TransferFunction":
        """Drop leading coefficients that are zero for every batch member."""
        return TransferFunction(K.trim(self.num, jnp), K.trim(self.den, jnp), self.delay, self.dt)

    def __getitem__(self, idx) -> "TransferFunction":
        """Select batch members (index on the leading axes)."""
        delay = self.delay
        if jnp.ndim(delay) > 0:
            delay = cast("jax.Array | NDArray", delay)[idx]  # ndim > 0: an array, not a scalar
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
        val = K.polyval(num, x, jnp) / K.polyval(den, x, jnp)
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
        n = K.polyval(self.num, jnp.asarray(x), jnp)
        d = K.polyval(self.den, jnp.asarray(x), jnp)
        return jnp.where(d == 0, jnp.inf * jnp.sign(jnp.where(n == 0, 1.0, n)), n / jnp.where(d == 0, 1.0, d))

    def hf_gain(self) -> jax.Array:
        """High-frequency gain k_hf = lim s^r·G(s), r the relative degree (continuous)."""
        num, den = K.trim(self.num, jnp), K.trim(self.den, jnp)
        return num[..., 0] / den[..., 0]

    def poles(self) -> np.ndarray:
        """Roots of the denominator, shape batch + (deg,) (complex)."""
        return K.roots(self.den, np)

    def zeros(self) -> np.ndarray:
        """Roots of the numerator, shape batch + (deg,) (complex)."""
        return K.roots(self.num, np)

    # ----------------------------------------------------------------- algebra
    def _coerce(self, other) -> "TransferFunction":
        if isinstance(other, TransferFunction):
            if other.dt != self.dt:
                raise QFTInputError("dt", (self.dt, other.dt), "cannot combine systems with different sample times")
            return other
        return TransferFunction(jnp.atleast_1d(jnp.asarray(other, dtype=float)), jnp.ones(1), 0.0, self.dt)

    def series(self, other) -> "TransferFunction":
        o = self._coerce(other)
        return TransferFunction(K.polymul(self.num, o.num, jnp), K.polymul(self.den, o.den, jnp),
                                jnp.asarray(self.delay) + jnp.asarray(o.delay), self.dt)

    __mul__ = series

    def __rmul__(self, other):
        return self._coerce(other).series(self)

    def parallel(self, other) -> "TransferFunction":
        o = self._coerce(other)
        _require_same_delay(self, o)
        return TransferFunction(K.polyadd(K.polymul(self.num, o.den, jnp), K.polymul(o.num, self.den, jnp), jnp),
                                K.polymul(self.den, o.den, jnp), self.delay, self.dt)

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
        num = K.polymul(self.num, o.den, jnp)
        den = K.polyadd(K.polymul(self.den, o.den, jnp), -sign * K.polymul(self.num, o.num, jnp), jnp)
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
            num, den = K.bilinear(self.num, self.den, K.tustin_constant(dt, prewarp_rad_s, "prewarp_rad_s"), False, jnp)
        elif method == "zoh":
            self.require_proper("c2d(zoh)")
            num, den = K.zoh(self.num, self.den, dt, jnp)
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
            num, den = K.bilinear(self.num, self.den, K.tustin_constant(dt, prewarp_rad_s, "prewarp_rad_s"), True, jnp)
            t = TransferFunction(num, den, self.delay, None).trimmed()
        elif method == "zoh":
            _require_unbatched(self)
            t = TransferFunction(*K.d2c_zoh(self.num, self.den, dt))
        else:
            raise QFTInputError("method", method, "allowed: 'tustin', 'zoh'")
        lead = t.den[..., :1]
        return TransferFunction(t.num / lead, t.den / lead, self.delay, None)

    # ----------------------------------------------------------------- conversions
    def to_scipy(self):
        import scipy.signal as sig

        _require_unbatched(self)
        num, den = K.trim(np.asarray(self.num), np), K.trim(np.asarray(self.den), np)
        return sig.TransferFunction(num, den) if self.dt is None else sig.TransferFunction(num, den, dt=self.dt)

    @classmethod
    def from_scipy(cls, sys) -> "TransferFunction":
        import scipy.signal as sig

        if not isinstance(sys, sig.TransferFunction):
            sys = sys.to_tf()
        return cls(np.asarray(sys.num, float), np.asarray(sys.den, float), 0.0, sys.dt)

    def to_control(self):
        from qftjax.optional import import_optional
        control = import_optional("control", "TransferFunction.to_control (python-control)")

        _require_unbatched(self)
        num, den = K.trim(np.asarray(self.num), np), K.trim(np.asarray(self.den), np)
        dt = 0 if self.dt is None else self.dt
        return control.tf(num, den, dt)

    @classmethod
    def from_control(cls, sys) -> "TransferFunction":
        from qftjax.optional import import_optional
        control = import_optional("control", "TransferFunction.from_control (python-control)")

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


def _require_unbatched(sys: TransferFunction):
    if sys.batch_shape != ():
        raise QFTInputError("system", f"batch shape {sys.batch_shape}", "select one member first, e.g. sys[0]")


def _require_same_delay(a: TransferFunction, b: TransferFunction):
    if not np.allclose(np.asarray(a.delay), np.asarray(b.delay)):
        raise QFTInputError("delay", (np.asarray(a.delay).tolist(), np.asarray(b.delay).tolist()),
                            "parallel connection needs equal delays")


__all__ = ["TransferFunction", "tf", "zpk"]
