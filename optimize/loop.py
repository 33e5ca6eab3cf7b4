"""The loop that is tuned: effective plant responses, the realised controller, constraint margins.

Continuous loop: L_i(jω) = C(jω)·P_i(jω). Sampled loop (a :class:`qftjax.loop.SampledLoop`, the
flown loop the verifier checks): the plant is seen through a zero-order hold and
``computation_delay_samples`` samples of computation delay, P_e,i(ω) = P_i,zoh(e^{jωT})·e^{-jωT·d},
and the controller is the Tustin image (prewarped if the loop says so) of its realised form
(:func:`qftjax.linear.kernels.derivative_filter`, in the loop's ``filter_mode``). The Tustin
image evaluated on the unit circle equals the continuous realised controller at the warped
frequency c·tan(ωT/2), which is how it is evaluated here (exact, differentiable).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from optimize.structures import Structure
from qftjax.linear import kernels as K
from qftjax.linear.tf import TransferFunction
from qftjax.loop import SampledLoop


def plant_coeffs(plant, samples):
    t = plant.tf(samples)
    return jnp.asarray(t.num, float), jnp.asarray(t.den, float), jnp.asarray(t.delay, float)


def effective_plant(plant, samples, w, disc: SampledLoop | None) -> np.ndarray:
    """(N, F) complex responses of the plant as the controller sees it (NumPy: plant
    coefficients from :func:`qftjax.verify.plant_coeffs_np`, batched NumPy ZOH)."""
    from qftjax.linear.freqresp import freqresp_np
    from qftjax.linear.margins import NpTF
    from qftjax.verify import plant_coeffs_np
    w = np.asarray(w, float)
    t = plant_coeffs_np(plant, samples)
    if disc is None:
        return freqresp_np(t, w)
    nz, dz = K.zoh(t.num, t.den, disc.dt, np)
    H = freqresp_np(NpTF(nz, dz, np.zeros(nz.shape[:-1]), disc.dt), w)
    H = H * np.exp(-1j * w * disc.dt * disc.computation_delay_samples)[None]
    return H * np.exp(-1j * w[None, :] * np.reshape(t.delay, (-1, 1)))


# ----------------------------------------------------------------------------- controller side
def realised_freqresp_np(structure: Structure, controller: TransferFunction, theta, w, disc: SampledLoop | None):
    """NumPy response (F,) of the controller as flown (concrete theta): the structure's TF, or the
    verifier's discrete controller (:func:`qftjax.linear.realisation.sampled_controller`)."""
    from qftjax.linear.freqresp import freqresp_np
    from qftjax.linear.realisation import sampled_controller
    w = np.asarray(w, float)
    if disc is None:
        return freqresp_np(controller, w)
    Gd, _ = sampled_controller(controller, disc)
    return freqresp_np(Gd, w)


def realised_freqresp(structure: Structure, theta, w, disc: SampledLoop | None):
    """Response (batch + (F,)) of the controller as flown, at physical frequencies ``w`` (rad/s)."""
    if disc is None:
        return structure.freqresp(theta, w)
    wc = disc.warp(w, jnp)
    C = structure.freqresp(theta, wc)
    m = -structure.relative_degree
    if m <= 0 or disc.derivative_filter_hz is None:
        return C
    s = 1j * wc
    wf = disc.filter_cutoff_rad_s
    F = wf / (s + wf)
    if disc.filter_mode == "error":
        return C * F ** m
    num, den = structure.coefficients(theta)
    q, _ = K.polydiv(num, den, jnp)        # q: descending, degree m
    out = C
    for i in range(1, m + 1):
        qi = q[..., m - i]
        out = out + qi[..., None] * s ** i * (F ** i - 1.0)
    return out


def realised_coefficients(structure: Structure, theta, disc: SampledLoop | None):
    """Continuous realised controller (num, den): the structure itself when continuous, else
    :func:`qftjax.linear.kernels.derivative_filter` in the loop's mode."""
    num, den = structure.coefficients(theta)
    if disc is None or disc.derivative_filter_hz is None:
        return num, den
    return K.derivative_filter(num, den, disc.filter_cutoff_rad_s, disc.filter_mode, jnp)


def controller_tf(structure: Structure, theta, disc: SampledLoop | None = None) -> TransferFunction:
    """The controller for the verifier: the structure's TF (the verifier realises the filter)."""
    from optimize.structures import jitted
    num, den = jitted(structure, "coefficients")(jnp.asarray(np.asarray(theta, np.float64)))
    num, den = np.asarray(num), np.asarray(den)
    num, den = np.trim_zeros(num, "f") if np.any(num) else num[-1:], np.trim_zeros(den, "f")
    return TransferFunction(num, den)


def closed_loop_poly(structure, theta, nP, dP, disc: SampledLoop | None):
    """Characteristic polynomial of the nominal loop (s, or z with ZOH plant coefficients)."""
    nC, dC = realised_coefficients(structure, theta, disc)
    if disc is None:
        return K.polyadd(K.polymul(dC, dP, jnp), K.polymul(nC, nP, jnp), jnp)
    nCd, dCd = K.bilinear(nC, dC, K.tustin_constant(disc.dt, disc.prewarp_rad_s), False, jnp)
    zd = jnp.concatenate([jnp.ones(1), jnp.zeros(disc.computation_delay_samples)])
    return K.polyadd(K.polymul(K.polymul(dCd, dP, jnp), zd, jnp), K.polymul(nCd, nP, jnp), jnp)


def stability_margin(poly, discrete: bool):
    """> 0 when stable: -max Re(root) (continuous, rad/s, capped at 1) or 1 - max|root| (×100)."""
    r = jnp.linalg.eigvals(K.companion_matrix(poly, jnp))
    if discrete:
        return 100.0 * (1.0 - jnp.max(jnp.abs(r), -1))
    return jnp.minimum(-jnp.max(jnp.real(r), -1), 1.0)
