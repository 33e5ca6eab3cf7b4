"""Closed-loop stability (characteristic-polynomial roots and a Nyquist winding count) and
gain, phase and disk margins of batched loops L = G·P.

NumPy only: every function takes a :class:`~qftjax.linear.tf.TransferFunction` (or any object with
``num``, ``den``, ``delay`` and ``dt``) and converts its coefficients to NumPy on entry, so no
JAX operation is dispatched (each eager JAX op costs a compilation per new shape).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qftjax.linear.kernels import polyadd, polyval, roots
from qftjax.linear.tf import TransferFunction


@dataclass(frozen=True)
class NpTF:
    """NumPy view of a (batched) transfer function: the arrays the margin kernels use."""

    num: np.ndarray
    den: np.ndarray
    delay: np.ndarray
    dt: float | None

    @property
    def batch_shape(self) -> tuple:
        return np.broadcast_shapes(self.num.shape[:-1], self.den.shape[:-1], np.shape(self.delay))


def as_np(L) -> NpTF:
    if isinstance(L, NpTF):
        return L
    return NpTF(np.asarray(L.num, float), np.asarray(L.den, float), np.asarray(L.delay, float), L.dt)


def _eval(sys: TransferFunction, s: np.ndarray) -> np.ndarray:
    """Evaluate a batched TF at per-member points s (batch..., M) (complex), including delay."""
    sys = as_np(sys)
    num = sys.num[..., None, :]
    den = sys.den[..., None, :]
    val = polyval(num, s, np) / polyval(den, s, np)
    delay = np.asarray(sys.delay)
    if np.any(delay != 0):
        d = delay[..., None] if delay.ndim else delay
        val = val * (np.exp(-s * d) if sys.dt is None else np.exp(-np.log(s) * d / sys.dt))
    return val


def characteristic_polynomial(L: TransferFunction) -> np.ndarray:
    """den + num of the loop (delay ignored): closed-loop poles are its roots."""
    return polyadd(np.asarray(L.den, float), np.asarray(L.num, float), np)


def closed_loop_poles(L: TransferFunction) -> np.ndarray:
    return roots(characteristic_polynomial(L), np)


def stable_by_poles(L: TransferFunction, tol: float = 1e-9) -> np.ndarray:
    """Closed-loop stability of every member from its characteristic polynomial (no delay)."""
    p = closed_loop_poles(L)
    if L.dt is None:
        return np.all(p.real < -tol, axis=-1)
    return np.all(np.abs(p) < 1.0 - tol, axis=-1)


def nyquist_unstable_count(L: TransferFunction, w_max: float, n: int = 6000) -> np.ndarray:
    """Number of closed-loop poles in the open right half plane (continuous) or outside the unit
    circle (discrete) by the Nyquist criterion: Z = N_cw + P_ol. The contour runs just right of the
    imaginary axis (or just outside the unit circle), which indents around integrators and other
    imaginary-axis poles; pure delays are part of L. Returns float counts (integers up to
    numerical error; NaN where the grid was too coarse to track the phase)."""
    L = as_np(L)
    den_roots = roots(L.den, np)
    if L.dt is None:
        scale = max(w_max, 1.0)
        # just right of every imaginary-axis pole, including the numerical spread of repeated
        # ones (an integrator times a double-integrator plant: a triple root whose computed
        # copies sit up to ~eps^(1/3) off the axis); Z is the same for any sigma with no
        # closed-loop pole in 0 < Re s < sigma
        near = np.where((den_roots.real > 0) & (den_roots.real < 1e-3 * scale), den_roots.real, 0.0)
        sigma = max(1e-7 * scale, 2.0 * float(np.max(near, initial=0.0)))
        # extend the range until |L| is small, so the closing arc adds no winding
        for _ in range(6):
            tail = np.abs(_eval(L, np.broadcast_to(np.array([sigma + 1j * w_max]), L.batch_shape + (1,))))
            if np.all(tail < 1e-3):
                break
            w_max *= 10.0
        w = np.concatenate([[0.0], np.logspace(np.log10(sigma * 1e-3), np.log10(w_max), n)])
        s = sigma + 1j * w
        P_ol = np.sum(den_roots.real > sigma, axis=-1)
        F = 1.0 + _eval(L, np.broadcast_to(s, L.batch_shape + s.shape))
        dphi = np.angle(F[..., 1:] / F[..., :-1])
        total = 2.0 * np.sum(dphi, axis=-1)  # conjugate symmetry: negative frequencies mirror
        # closing arc at |s| -> inf: L(s) -> constant (proper), no winding; counter-clockwise
        # winding along increasing w equals -N_cw
        N_cw = -total / (2 * np.pi)
        Z = N_cw + P_ol
    else:
        # just outside the unit circle and the numerical spread of repeated roots on it (the
        # sampled integrator x double integrator: a triple root at z = 1 computed up to ~1e-4
        # off); Z is the same for any r with no closed-loop pole in 1 < |z| < r
        mag = np.abs(den_roots)
        near = np.where((mag > 1.0) & (mag < 1.0 + 1e-2), mag - 1.0, 0.0)
        r = 1.0 + max(1e-4, 2.0 * float(np.max(near, initial=0.0)))
        th = np.concatenate([[0.0], np.logspace(np.log10((r - 1.0) * 1e-3), np.log10(np.pi), n)])
        z = r * np.exp(1j * th)
        P_out = np.sum(np.abs(den_roots) > r, axis=-1)
        F = 1.0 + _eval(L, np.broadcast_to(z, L.batch_shape + z.shape))
        dphi = np.angle(F[..., 1:] / F[..., :-1])
        N_ccw = 2.0 * np.sum(dphi, axis=-1) / (2 * np.pi)
        # delay z^-d adds d poles at the origin (inside): the rational count is unchanged
        Z = P_out - N_ccw
    coarse = (np.max(np.abs(dphi), axis=-1) > 2.5) | (np.abs(Z - np.round(Z)) > 0.2)
    return np.where(coarse, np.nan, np.round(Z))


def _refine(fun, a, b, fa, iters: int = 60):
    """Vectorised bisection for sign changes of fun between a and b (arrays of same shape)."""
    for _ in range(iters):
        m = 0.5 * (a + b)
        fm = fun(m)
        left = np.sign(fm) == np.sign(fa)
        a = np.where(left, m, a)
        fa = np.where(left, fm, fa)
        b = np.where(left, b, m)
    return 0.5 * (a + b)


def margins(L: TransferFunction, w: np.ndarray) -> dict:
    """Gain margin (dB), phase margin (deg), disk margin of every member of a batched loop.

    Crossings are located on the grid ``w`` (rad/s) and refined by bisection on the exact
    response. Conventions follow ``control.stability_margins``: the gain margin is the smallest
    1/|L| over phase crossovers (-180° mod 360°), the phase margin the smallest 180° + ∠L over gain
    crossovers; inf where there is no crossover. The balanced disk margin is α = 2/max|S − T|,
    reported with its gain (dB) and phase (deg) equivalents (as ``control.disk_margins``).
    """
    w = np.asarray(w, float)
    L = as_np(L)
    batch = L.batch_shape
    bs = batch if batch else (1,)
    nb = int(np.prod(bs))
    flat = NpTF(np.broadcast_to(L.num, bs + L.num.shape[-1:]).reshape(nb, -1),
                np.broadcast_to(L.den, bs + L.den.shape[-1:]).reshape(nb, -1),
                np.broadcast_to(L.delay, bs).reshape(nb), L.dt)

    def resp(wq):
        x = 1j * wq if L.dt is None else np.exp(1j * wq * L.dt)
        return _eval(flat, x)

    Lw = resp(np.broadcast_to(w, (nb, w.size)))
    mag = np.abs(Lw)
    ph = np.unwrap(np.angle(Lw), axis=-1)
    gm = np.full(nb, np.inf)
    gm_up = np.full(nb, np.inf)   # gain-increase margin (crossovers with |L| < 1)
    gm_down = np.full(nb, 0.0)    # gain-reduction margin (crossovers with |L| > 1)
    pm = np.full(nb, np.inf)
    wgc = np.full(nb, np.nan)
    wpc = np.full(nb, np.nan)
    # gain crossovers
    g = np.log(mag)
    idx_b, idx_w = np.nonzero(np.sign(g[:, 1:]) != np.sign(g[:, :-1]))
    if idx_b.size:
        def fg(wq):
            return np.log(np.abs(resp_at(wq)))
        resp_at = _pointwise(flat, idx_b, L.dt)
        wc = _refine(fg, w[idx_w], w[idx_w + 1], g[idx_b, idx_w])
        Lc = resp_at(wc)
        pmv = np.mod(np.degrees(np.angle(Lc)) + 360.0, 360.0) - 180.0
        for b, v, wv in zip(idx_b, pmv, wc):
            if abs(v) < abs(pm[b]):
                pm[b], wgc[b] = v, wv
    # phase crossovers: phase = -180 (mod 360)
    q = (ph + np.pi) / (2 * np.pi)
    k = np.floor(q)
    idx_b, idx_w = np.nonzero(k[:, 1:] != k[:, :-1])
    if idx_b.size:
        level = np.maximum(k[idx_b, idx_w], k[idx_b, idx_w + 1]) * 2 * np.pi - np.pi
        resp_at = _pointwise(flat, idx_b, L.dt)
        ref_ph = ph[idx_b, idx_w]

        def fp(wq):
            a = np.angle(resp_at(wq))
            a = a + 2 * np.pi * np.round((ref_ph - a) / (2 * np.pi))
            return a - level
        wc = _refine(fp, w[idx_w], w[idx_w + 1], ph[idx_b, idx_w] - level)
        Lc = resp_at(wc)
        ok = np.real(Lc) < 0
        for b, lc, wv, good in zip(idx_b, Lc, wc, ok):
            if good:
                v = 1.0 / abs(lc)
                if v < gm[b]:
                    gm[b], wpc[b] = v, wv
                if v > 1.0:
                    gm_up[b] = min(gm_up[b], v)
                else:
                    gm_down[b] = max(gm_down[b], v)
    S = 1.0 / (1.0 + Lw)
    T = Lw * S
    peak = np.max(np.abs(S - T), axis=-1) / 2.0
    alpha = 1.0 / peak
    with np.errstate(divide="ignore", invalid="ignore"):
        dgm = np.where(alpha < 2, 20 * np.log10((1 + alpha / 2) / (1 - alpha / 2)), np.inf)
    dpm = np.degrees(2 * np.arctan(alpha / 2))
    with np.errstate(divide="ignore"):
        gm_down_db = 20 * np.log10(gm_down)
    out = {"gain_margin": gm, "gain_margin_db": 20 * np.log10(gm),
           "gain_increase_margin_db": 20 * np.log10(gm_up), "gain_reduction_margin_db": gm_down_db, "phase_margin_deg": pm,
           "gain_crossover_rad_s": wgc, "phase_crossover_rad_s": wpc,
           "disk_margin_alpha": alpha, "disk_gain_margin_db": dgm, "disk_phase_margin_deg": dpm,
           "peak_T": np.max(np.abs(T), -1), "peak_S": np.max(np.abs(S), -1)}
    return {k_: v.reshape(batch) if batch else v[0] for k_, v in out.items()}


def _pointwise(flat: NpTF, members: np.ndarray, dt):
    num = np.asarray(flat.num)[members]
    den = np.asarray(flat.den)[members]
    delay = np.asarray(flat.delay)[members]

    def f(wq):
        x = 1j * wq if dt is None else np.exp(1j * wq * dt)
        val = polyval(num, x, np) / polyval(den, x, np)
        if np.any(delay != 0):
            val = val * np.exp(-1j * wq * delay)
        return val
    return f


__all__ = ["margins", "stable_by_poles", "nyquist_unstable_count", "closed_loop_poles",
           "characteristic_polynomial"]
