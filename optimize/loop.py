"""The loop that is tuned: effective plant responses, the realised controller, constraint margins.

Continuous loop: L_i(jω) = C(jω)·P_i(jω). Discretised loop (``Discretisation``): the plant is seen
through a zero-order hold and ``delay_samples`` samples of computation delay,
P_e,i(ω) = P_i,zoh(e^{jωT})·e^{-jωT·d}, and the controller is the Tustin image of its realised form
(the polynomial part of an improper controller through the derivative low-pass F(s) = ω_f/(s+ω_f)).
The Tustin image evaluated on the unit circle equals the continuous realised controller at the
warped frequency (2/T)·tan(ωT/2), which is how it is evaluated here (exact, differentiable).
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import QFTInputError
from qftjax.linear.tf import TransferFunction, companion_ss, polyadd, polymul
from optimize.structures import Structure

FILTER_MODES = ("derivative", "error")


@dataclass(frozen=True)
class Discretisation:
    """Sampled-data loop: rate (Hz), derivative low-pass (Hz), computation delay (samples)."""

    rate_hz: float = 400.0
    derivative_filter_hz: float = 20.0
    delay_samples: int = 1
    filter_mode: str = "derivative"

    def __post_init__(self):
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise QFTInputError("design.tune.rate_hz", self.rate_hz, "a rate > 0 Hz")
        if not (np.isfinite(self.derivative_filter_hz) and 0 < self.derivative_filter_hz < self.rate_hz / 2):
            raise QFTInputError("design.tune.derivative_filter_hz", self.derivative_filter_hz,
                                "a cutoff > 0 Hz and below the Nyquist frequency")
        if not (isinstance(self.delay_samples, int) and 0 <= self.delay_samples <= 10):
            raise QFTInputError("design.tune.delay_samples", self.delay_samples, "an integer 0..10")
        if self.filter_mode not in FILTER_MODES:
            raise QFTInputError("design.tune.filter_mode", self.filter_mode, f"allowed: {list(FILTER_MODES)}")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def wf(self) -> float:
        return 2 * np.pi * self.derivative_filter_hz

    def warp(self, w):
        return 2.0 / self.dt * jnp.tan(jnp.asarray(w) * self.dt / 2.0)

    def to_verify(self) -> dict:
        return {"rate_hz": self.rate_hz, "derivative_filter_hz": self.derivative_filter_hz}


# ----------------------------------------------------------------------------- plant side
def zoh_freqresp(num, den, w, dt, delay_samples=0):
    """ZOH-equivalent response P_zoh(e^{jωT})·e^{-jωT·d} of batched proper continuous num/den
    (descending, last axis; leading coefficient nonzero). Differentiable (expm)."""
    A, _, C, D = companion_ss(jnp.asarray(num, float), jnp.asarray(den, float))
    n = A.shape[-1]
    Cv = C[..., 0, :]
    batch = A.shape[:-2]
    M = jnp.zeros(batch + (n + 1, n + 1)).at[..., :n, :n].set(A * dt).at[..., 0, n].set(dt)
    E = expm_taylor(M)
    Ad, Bd = E[..., :n, :n], E[..., :n, n]
    z = jnp.exp(1j * jnp.asarray(w) * dt)                                  # (F,)
    zI = z[:, None, None] * jnp.eye(n)                                     # (F, n, n)
    X = jnp.linalg.solve(zI - Ad[..., None, :, :], jnp.broadcast_to(Bd[..., None, :, None], batch + (z.size, n, 1)) + 0j)
    H = jnp.einsum("...n,...fn->...f", Cv + 0j, X[..., 0]) + D[..., None]
    return H * z ** (-delay_samples)


def expm_taylor(M, order: int = 14, max_squarings: int = 12):
    """Matrix exponential of a batch (..., n, n) in JAX: Taylor series of order 14 after scaling
    by 2^-s with ||M/2^s||_1 <= 0.5 (s <= 12, selected per matrix), then s squarings. A small,
    branch-free graph (jax.scipy.linalg.expm's Pade branches and their gradients compile for
    seconds); exact to float64 rounding for ||M||_1 <= 2048."""
    nrm = jnp.max(jnp.sum(jnp.abs(M), -2), -1)
    s = jnp.clip(jnp.ceil(jnp.log2(jnp.maximum(nrm, 1e-300) / 0.5)), 0, max_squarings)
    A = M / (2.0 ** s)[..., None, None]
    eye = jnp.broadcast_to(jnp.eye(M.shape[-1]), M.shape)
    E, term = eye, eye
    for k in range(1, order + 1):
        term = term @ A / k
        E = E + term
    for j in range(max_squarings):
        E = jnp.where((s > j)[..., None, None], E @ E, E)
    return E


def plant_coeffs(plant, samples):
    t = plant.tf(samples)
    return jnp.asarray(t.num, float), jnp.asarray(t.den, float), jnp.asarray(t.delay, float)


def zoh_freqresp_np(num, den, w, dt, delay_samples=0) -> np.ndarray:
    """NumPy/SciPy twin of :func:`zoh_freqresp` (no compilation; for fixed plant sets)."""
    import scipy.linalg
    num, den = np.atleast_2d(np.asarray(num, float)), np.atleast_2d(np.asarray(den, float))
    n = den.shape[-1] - 1
    num = np.concatenate([np.zeros((num.shape[0], n + 1 - num.shape[-1])), num], -1)
    num, den = num / den[:, :1], den / den[:, :1]
    D = num[:, 0]
    Cv = num[:, 1:] - D[:, None] * den[:, 1:]
    z = np.exp(1j * np.asarray(w, float) * dt)
    out = np.empty((den.shape[0], z.size), complex)
    for i in range(den.shape[0]):
        M = np.zeros((n + 1, n + 1))
        M[0, :n] = -den[i, 1:] * dt
        M[np.arange(1, n), np.arange(n - 1)] = dt
        M[0, n] = dt
        E = scipy.linalg.expm(M)
        Ad, Bd = E[:n, :n], E[:n, n]
        X = np.linalg.solve(z[:, None, None] * np.eye(n) - Ad[None], np.broadcast_to(Bd[None, :, None], (z.size, n, 1)) + 0j)
        out[i] = X[..., 0] @ Cv[i] + D[i]
    return out * z[None] ** (-delay_samples)


def effective_plant(plant, samples, w, disc: Discretisation | None) -> np.ndarray:
    """(N, F) complex responses of the plant as the controller sees it (NumPy: plant
    coefficients from :func:`qftjax.verify.plant_coeffs_np`, batched NumPy ZOH)."""
    from qftjax.verify import freqresp_np, plant_coeffs_np, zoh_np
    from qftjax.linear.margins import NpTF
    w = np.asarray(w, float)
    t = plant_coeffs_np(plant, samples)
    if disc is None:
        return freqresp_np(t, w)
    nz, dz = zoh_np(t.num, t.den, disc.dt)
    H = freqresp_np(NpTF(nz, dz, np.zeros(nz.shape[:-1]), disc.dt), w)
    H = H * np.exp(-1j * w * disc.dt * disc.delay_samples)[None]
    return H * np.exp(-1j * w[None, :] * np.reshape(t.delay, (-1, 1)))


# ----------------------------------------------------------------------------- controller side
def _poly_divmod(num, den):
    """Quotient and remainder of batched polynomials (static degrees, den leading coeff != 0)."""
    nq = num.shape[-1] - den.shape[-1] + 1
    r = num
    q = []
    for i in range(nq):
        c = r[..., i] / den[..., 0]
        q.append(c)
        r = r.at[..., i:i + den.shape[-1]].add(-c[..., None] * den)
    return jnp.stack(q, -1), r[..., nq:]


def realised_freqresp_np(structure: Structure, controller: TransferFunction, theta, w, disc: Discretisation | None):
    """NumPy response (F,) of the controller as flown (concrete theta): the structure's TF, or the
    Tustin image of its derivative-filtered realisation (``filter_mode="derivative"``, the
    verifier's realisation); the ``error`` mode goes through the jitted JAX form."""
    from qftjax.verify import freqresp_np, sampled_loop_parts_np
    from qftjax.linear.margins import NpTF
    w = np.asarray(w, float)
    if disc is None:
        return freqresp_np(controller, w)
    if disc.filter_mode == "derivative":
        one = NpTF(np.array([1.0]), np.array([1.0]), np.zeros(()), None)
        Gd, _, _ = sampled_loop_parts_np(controller, one, disc.rate_hz, disc.derivative_filter_hz, None, 0)
        return freqresp_np(Gd, w)
    key = (structure, disc)
    if key not in _REALISED:
        _REALISED[key] = jax.jit(lambda th, ww: realised_freqresp(structure, th, ww, disc))
    return np.asarray(_REALISED[key](jnp.asarray(np.asarray(theta, np.float64)), jnp.asarray(w)))


_REALISED: dict = {}


def realised_freqresp(structure: Structure, theta, w, disc: Discretisation | None):
    """Response (batch + (F,)) of the controller as flown, at physical frequencies ``w`` (rad/s)."""
    if disc is None:
        return structure.freqresp(theta, w)
    wc = disc.warp(w)
    C = structure.freqresp(theta, wc)
    m = -structure.relative_degree
    if m <= 0:
        return C
    s = 1j * wc
    F = disc.wf / (s + disc.wf)
    if disc.filter_mode == "error":
        return C * F ** m
    num, den = structure.coefficients(theta)
    q, _ = _poly_divmod(num, den)          # q: descending, degree m
    out = C
    for i in range(1, m + 1):
        qi = q[..., m - i]
        out = out + qi[..., None] * s ** i * (F ** i - 1.0)
    return out


def realised_coefficients(structure: Structure, theta, disc: Discretisation | None):
    """Continuous realised controller (num, den): the structure itself when continuous."""
    num, den = structure.coefficients(theta)
    m = -structure.relative_degree
    if disc is None or m <= 0:
        return num, den
    wf = disc.wf
    filt = jnp.array([1.0, wf])
    fm = jnp.ones(1)
    for _ in range(m):
        fm = polymul(fm, filt)
    if disc.filter_mode == "error":
        return num * wf ** m, polymul(den, fm)
    q, r = _poly_divmod(num, den)
    acc = polymul(r, fm)
    for i in range(m + 1):   # q_i s^i (wf/(s+wf))^i  ->  q_i s^i wf^i (s+wf)^(m-i) over (s+wf)^m
        term = jnp.concatenate([jnp.ones(1), jnp.zeros(i)])
        for _ in range(m - i):
            term = polymul(term, filt)
        acc = polyadd(acc, polymul(q[..., m - i:m - i + 1] * wf ** i * den[..., :1] ** 0, polymul(term, den)))
    return acc, polymul(den, fm)


def controller_tf(structure: Structure, theta, disc: Discretisation | None = None) -> TransferFunction:
    """The controller for the verifier: the structure's TF (the verifier realises the filter)."""
    from optimize.structures import jitted
    num, den = jitted(structure, "coefficients")(jnp.asarray(np.asarray(theta, np.float64)))
    num, den = np.asarray(num), np.asarray(den)
    num, den = np.trim_zeros(num, "f") if np.any(num) else num[-1:], np.trim_zeros(den, "f")
    return TransferFunction(num, den)


def closed_loop_poly(structure, theta, nP, dP, disc: Discretisation | None):
    """Characteristic polynomial of the nominal loop (s, or z with ZOH plant coefficients)."""
    nC, dC = realised_coefficients(structure, theta, disc)
    if disc is None:
        return polyadd(polymul(dC, dP), polymul(nC, nP))
    c = 2.0 / disc.dt
    from qftjax.linear.tf import _bilinear  # the lead's Tustin substitution (pure jnp)
    nCd, dCd = _bilinear(nC, dC, c, inverse=False)
    zd = jnp.concatenate([jnp.ones(1), jnp.zeros(disc.delay_samples)])
    return polyadd(polymul(polymul(dCd, dP), zd), polymul(nCd, nP))


def stability_margin(poly, discrete: bool):
    """> 0 when stable: -max Re(root) (continuous, rad/s, capped at 1) or 1 - max|root| (×100)."""
    p = poly / poly[..., :1]
    n = p.shape[-1] - 1
    comp = jnp.zeros(p.shape[:-1] + (n, n)).at[..., 0, :].set(-p[..., 1:])
    comp = comp.at[..., jnp.arange(1, n), jnp.arange(n - 1)].set(1.0)
    r = jnp.linalg.eigvals(comp)
    if discrete:
        return 100.0 * (1.0 - jnp.max(jnp.abs(r), -1))
    return jnp.minimum(-jnp.max(jnp.real(r), -1), 1.0)
