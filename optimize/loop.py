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
from qftjax.lti import TransferFunction, companion_ss, polyadd, polymul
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
    E = jax.vmap(jax.scipy.linalg.expm)(M.reshape((-1, n + 1, n + 1))).reshape(M.shape)
    Ad, Bd = E[..., :n, :n], E[..., :n, n]
    z = jnp.exp(1j * jnp.asarray(w) * dt)                                  # (F,)
    zI = z[:, None, None] * jnp.eye(n)                                     # (F, n, n)
    X = jnp.linalg.solve(zI - Ad[..., None, :, :], jnp.broadcast_to(Bd[..., None, :, None], batch + (z.size, n, 1)) + 0j)
    H = jnp.einsum("...n,...fn->...f", Cv + 0j, X[..., 0]) + D[..., None]
    return H * z ** (-delay_samples)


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
    """(N, F) complex responses of the plant as the controller sees it (NumPy)."""
    w = np.asarray(w, float)
    if disc is None:
        return np.asarray(plant.freqresp(samples, w))
    t = plant.tf(samples)
    num, den = np.asarray(t.num, float), np.asarray(t.den, float)
    delay = np.broadcast_to(np.asarray(t.delay, float), den.shape[:-1])
    H = zoh_freqresp_np(num, den, w, disc.dt, disc.delay_samples)
    return H * np.exp(-1j * w[None, :] * delay.reshape(-1, 1))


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
    num, den = structure.coefficients(jnp.asarray(theta, float))
    return TransferFunction(np.asarray(num), np.asarray(den)).trimmed()


def closed_loop_poly(structure, theta, nP, dP, disc: Discretisation | None):
    """Characteristic polynomial of the nominal loop (s, or z with ZOH plant coefficients)."""
    nC, dC = realised_coefficients(structure, theta, disc)
    if disc is None:
        return polyadd(polymul(dC, dP), polymul(nC, nP))
    c = 2.0 / disc.dt
    from qftjax.lti import _bilinear  # the lead's Tustin substitution (pure jnp)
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
