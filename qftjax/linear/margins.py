"""Closed-loop stability (characteristic-polynomial roots and a Nyquist winding count) and
gain, phase and disk margins of batched loops L = G·P.

NumPy only: every function takes a :class:`~qftjax.linear.tf.TransferFunction` (or any object with
``num``, ``den``, ``delay`` and ``dt``) and converts its coefficients to NumPy on entry, so no
JAX operation is dispatched (each eager JAX op costs a compilation per new shape).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from qftjax.linear.kernels import polyadd, polyval, polyval_grid, powers_of, roots

if TYPE_CHECKING:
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


def _eval(sys: TransferFunction | NpTF, s: np.ndarray) -> np.ndarray:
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


# The plants x frequencies work runs in blocks of members of about this many points: the
# temporaries of a block stay in the L2 cache (one (10^4, 1500) complex array is 240 MB, a
# block's 0.5 MB; 2^15 was the fastest of 2^13..2^19 on the verify_speed benchmark), and each
# member's result does not depend on the blocking.
BLOCK_POINTS = 1 << 15


def member_blocks(n_members: int, n_points: int, points: int | None = None) -> list:
    """Slices of ``n_members`` members, each block about ``points`` (default
    :data:`BLOCK_POINTS`) members x points."""
    size = max(1, (BLOCK_POINTS if points is None else points) // max(1, n_points))
    return [slice(i, min(i + size, n_members)) for i in range(0, n_members, size)]


def flat_members(L) -> tuple:
    """(NpTF with one leading member axis, batch shape): the members of a batched TF in a row."""
    L = as_np(L)
    batch = L.batch_shape
    bs = batch if batch else (1,)
    nb = int(np.prod(bs))
    flat = NpTF(np.broadcast_to(L.num, bs + L.num.shape[-1:]).reshape(nb, -1),
                np.broadcast_to(L.den, bs + L.den.shape[-1:]).reshape(nb, -1),
                np.broadcast_to(L.delay, bs).reshape(nb), L.dt)
    return flat, batch


def take_members(t: NpTF, sl) -> NpTF:
    """Members ``sl`` (a slice or index array) of a TF with at most one batch axis; unbatched
    parts pass through."""
    def cut(a, core):
        a = np.asarray(a)
        return a[sl] if a.ndim > core else a
    return NpTF(cut(t.num, 1), cut(t.den, 1), cut(t.delay, 0), t.dt)


def grid_points(w, dt) -> np.ndarray:
    """s = jw (continuous, dt None) or z = e^{jw dt} of the frequencies w (rad/s)."""
    w = np.asarray(w, float)
    return 1j * w if dt is None else np.exp(1j * w * dt)


def eval_on_grid(sys, x, V=None) -> np.ndarray:
    """A batched TF at points x (F,) shared by every member (s or z values): batch + (F,), delay
    included (a delay common to all members is evaluated once, on the grid). ``V``: the table of
    powers of x (:func:`qftjax.linear.kernels.powers_of`), reused across calls when given."""
    t = as_np(sys)
    x = np.asarray(x, complex)
    if V is None:
        V = powers_of(x, max(t.num.shape[-1], t.den.shape[-1]))
    val = polyval_grid(t.num, x, V) / polyval_grid(t.den, x, V)
    d = np.asarray(t.delay, float)
    if np.any(d != 0):
        def factor(dd):
            return np.exp(-x * dd) if t.dt is None else np.exp(-np.log(x) * dd / t.dt)
        if d.ndim == 0 or np.all(d == d.flat[0]):
            val = val * factor(float(d.flat[0]))
        else:
            val = val * factor(d[..., None])
    return val


def characteristic_polynomial(L: TransferFunction | NpTF) -> np.ndarray:
    """den + num of the loop (delay ignored): closed-loop poles are its roots."""
    return polyadd(np.asarray(L.den, float), np.asarray(L.num, float), np)


def closed_loop_poles(L: TransferFunction | NpTF) -> np.ndarray:
    return roots(characteristic_polynomial(L), np)


def stable_by_poles(L: TransferFunction | NpTF, tol: float = 1e-9) -> np.ndarray:
    """Closed-loop stability of every member from its characteristic polynomial (no delay)."""
    p = closed_loop_poles(L)
    if L.dt is None:
        return np.all(p.real < -tol, axis=-1)
    return np.all(np.abs(p) < 1.0 - tol, axis=-1)


def nyquist_unstable_count(L: TransferFunction | NpTF, w_max: float, n: int = 6000) -> np.ndarray:
    """Number of closed-loop poles in the open right half plane (continuous) or outside the unit
    circle (discrete) by the Nyquist criterion: Z = N_cw + P_ol. The contour runs just right of the
    imaginary axis (or just outside the unit circle), which indents around integrators and other
    imaginary-axis poles; pure delays are part of L. Returns float counts (integers up to
    numerical error; NaN where the grid was too coarse to track the phase).

    The contour is chosen once for the whole batch; the winding is then summed over blocks of
    members (:func:`member_blocks`), each member's count independent of the blocking."""
    L = as_np(L)
    batch = L.batch_shape
    den_roots = _open_loop_poles(L.den)
    if L.dt is None:
        scale = max(w_max, 1.0)
        # just right of every imaginary-axis pole, including the numerical spread of repeated
        # ones (a repeated root's computed copies sit up to ~eps^(1/m) of the roots' scale off
        # the axis; exact roots at s = 0, trailing zero coefficients, are taken out first); Z
        # is the same for any sigma with no closed-loop pole in 0 < Re s < sigma
        re = den_roots.real
        rscale = np.max(np.abs(den_roots), axis=-1, keepdims=True, initial=0.0)
        near = np.where(_repeated_spread(den_roots, re, 1e-3 * rscale), re, 0.0)
        sigma = max(1e-7 * scale, 2.0 * float(np.max(near, initial=0.0)))
        # extend the range until |L| is small, so the closing arc adds no winding
        for _ in range(6):
            tail = np.abs(_eval(L, np.broadcast_to(np.array([sigma + 1j * w_max]), batch + (1,))))
            if np.all(tail < 1e-3):
                break
            w_max *= 10.0
        w = np.concatenate([[0.0], np.logspace(np.log10(sigma * 1e-3), np.log10(w_max), n)])
        x = sigma + 1j * w
        n_out = np.sum(den_roots.real > sigma, axis=-1)
    else:
        # just outside the unit circle and the numerical spread of repeated roots on it (the
        # sampled integrator x double integrator: a triple root at z = 1 computed up to ~1e-4
        # off); Z is the same for any r with no closed-loop pole in 1 < |z| < r
        mag = np.abs(den_roots)
        near = np.where(_repeated_spread(den_roots, mag - 1.0, 1e-3), mag - 1.0, 0.0)
        r = 1.0 + max(1e-4, 2.0 * float(np.max(near, initial=0.0)))
        th = np.concatenate([[0.0], np.logspace(np.log10((r - 1.0) * 1e-3), np.log10(np.pi), n)])
        x = r * np.exp(1j * th)
        n_out = np.sum(np.abs(den_roots) > r, axis=-1)
    flat, _ = flat_members(L)
    nb = flat.num.shape[0]
    # the contour points x are shared by every member: F = 1 + L(x) block by block
    V = powers_of(x, max(flat.num.shape[-1], flat.den.shape[-1]))
    total = np.empty(nb)
    jump = np.empty(nb)
    for sl in member_blocks(nb, x.size):
        F = eval_on_grid(take_members(flat, sl), x, V)
        F += 1.0
        # phase step between neighbouring contour points: arg(F_{k+1} conj(F_k)) = arg(F_{k+1}/F_k)
        dphi = np.angle(F[:, 1:] * np.conj(F[:, :-1]))
        total[sl] = 2.0 * np.sum(dphi, axis=-1)     # conjugate symmetry: negative frequencies mirror
        jump[sl] = np.max(np.abs(dphi), axis=-1)
    total = total.reshape(batch)
    jump = jump.reshape(batch)
    if L.dt is None:
        # closing arc at |s| -> inf: L(s) -> constant (proper), no winding; counter-clockwise
        # winding along increasing w equals -N_cw
        Z = -total / (2 * np.pi) + n_out
    else:
        # delay z^-d adds d poles at the origin (inside): the rational count is unchanged
        Z = n_out - total / (2 * np.pi)
    coarse = (jump > 2.5) | (np.abs(Z - np.round(Z)) > 0.2)
    return np.where(coarse, np.nan, np.round(Z))


def _open_loop_poles(den) -> np.ndarray:
    """Roots of the (batched) loop denominator; the exact roots at the origin (trailing zero
    coefficients shared by every member: integrators, the sampled loop's z^d) as exact zeros
    rather than as the companion matrix's spread of a multiple eigenvalue."""
    den = np.asarray(den, float)
    flat = den.reshape(-1, den.shape[-1])
    nz = 0
    while nz < den.shape[-1] - 1 and not np.any(flat[:, den.shape[-1] - 1 - nz]):
        nz += 1
    r = roots(den[..., :den.shape[-1] - nz], np)
    if not nz:
        return r
    return np.concatenate([r, np.zeros(r.shape[:-1] + (nz,), complex)], axis=-1)


def _repeated_spread(p: np.ndarray, excess: np.ndarray, window) -> np.ndarray:
    """Which roots ``p`` (batch + (d,)) just beyond the stability boundary (0 < ``excess`` <
    ``window``: Re p, or |z| - 1) are the numerical spread of a repeated root on it: those with
    another root of the same member within 4 x their excess (the m computed copies of an m-fold
    root lie on a small circle around it: the outermost one's neighbours are within 2·sqrt(3)
    times its excess for m <= 3). An isolated root, however close, is a real pole beyond."""
    cand = (excess > 0) & (excess < window)
    out = np.zeros(p.shape, bool)
    idx = np.nonzero(cand)
    if not idx[0].size:
        return out
    member = p[idx[:-1]]                # (n_cand, d): the roots of each candidate's member
    pc = p[idx]
    dist = np.abs(member - pc[..., None])
    dist[np.arange(pc.size), idx[-1]] = np.inf
    out[idx] = np.min(dist, axis=-1, initial=np.inf) < 4.0 * excess[idx]
    return out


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


def _first_smallest(member: np.ndarray, key: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per member, the index of its first entry (in array order) with the smallest ``key`` among
    the ``valid`` ones: what a loop keeping strict improvements (``key < best``) selects."""
    i = np.flatnonzero(valid)
    if not i.size:
        return i
    o = i[np.lexsort((i, key[i], member[i]))]
    return o[np.concatenate([[True], member[o][1:] != member[o][:-1]])]


def margins(L: TransferFunction | NpTF, w: np.ndarray, Lw: np.ndarray | None = None) -> dict:
    """Gain margin (dB), phase margin (deg), disk margin of every member of a batched loop.

    Crossings are located on the grid ``w`` (rad/s) and refined by bisection on the exact
    response. Conventions follow ``control.stability_margins``: the gain margin is the smallest
    1/|L| over phase crossovers (-180° mod 360°), the phase margin the smallest 180° + ∠L over gain
    crossovers; inf where there is no crossover. The balanced disk margin is α = 2/max|S − T|,
    reported with its gain (dB) and phase (deg) equivalents (as ``control.disk_margins``).

    ``Lw``: the loop's response on ``w`` (batch + (len(w),)) when the caller has it already (the
    verifier's G(jω)·P(jω)); else it is evaluated here. The grid work runs in blocks of members
    (:func:`member_blocks`), the bisections once for all crossings (:class:`MarginAccumulator`).
    """
    w = np.asarray(w, float)
    L = as_np(L)
    acc = MarginAccumulator(L, w)
    nb = acc.n
    if Lw is not None:
        Lw = np.broadcast_to(Lw, (acc.batch if acc.batch else (1,)) + (w.size,)).reshape(nb, w.size)
        for sl in member_blocks(nb, w.size):
            acc.add(sl, Lw[sl])
    else:
        x = grid_points(w, L.dt)
        V = powers_of(x, max(acc.flat.num.shape[-1], acc.flat.den.shape[-1]))
        for sl in member_blocks(nb, w.size):
            acc.add(sl, eval_on_grid(take_members(acc.flat, sl), x, V))
    return acc.result()


class MarginAccumulator:
    """:func:`margins` of a batched loop ``L`` on grid ``w``, fed block by block with the loop's
    response (``add(members, Lw)``; the blocks must cover every member once), then
    :meth:`result`. The grid work (crossing detection, disk margins, peaks) is per block; the
    bisections on the exact response run once, over every crossing of every member."""

    def __init__(self, L, w):
        self.w = np.asarray(w, float)
        self.flat, self.batch = flat_members(as_np(L))
        self.n = self.flat.num.shape[0]
        self.grid = {k: np.full(self.n, np.nan) for k in ("peak", "peak_T", "peak_S")}
        self.gain_x, self.phase_x = [], []

    def add(self, sl, Lw: np.ndarray) -> None:
        off = np.arange(self.n)[sl]
        re, im = Lw.real, Lw.imag
        mag2 = re * re + im * im
        # gain crossovers: |L| - 1 changes sign between grid points
        sg = np.sign(mag2 - 1.0)
        ib, iw = np.nonzero(sg[:, 1:] != sg[:, :-1])
        if ib.size:
            with np.errstate(divide="ignore", invalid="ignore"):
                self.gain_x.append((off[ib], iw, np.log(np.abs(Lw[ib, iw]))))
        # phase crossovers (phase = -180 mod 360, by the unwrapped phase on the grid): only
        # where Im L does not keep one strict sign can the unwrapped phase pass an odd multiple
        # of 180 deg; there, unwrap the two neighbours as numpy.unwrap does
        keep = ((im[:, 1:] > 0) & (im[:, :-1] > 0)) | ((im[:, 1:] < 0) & (im[:, :-1] < 0))
        ib, iw = np.nonzero(~keep)
        if ib.size:
            a0 = np.angle(Lw[ib, iw])
            a1 = np.angle(Lw[ib, iw + 1])
            dd = a1 - a0
            ddmod = np.mod(dd + np.pi, 2 * np.pi) - np.pi
            ddmod = np.where((ddmod == -np.pi) & (dd > 0), np.pi, ddmod)
            ph1 = a1 + np.where(np.abs(dd) < np.pi, 0.0, ddmod - dd)
            k0 = np.floor((a0 + np.pi) / (2 * np.pi))
            k1 = np.floor((ph1 + np.pi) / (2 * np.pi))
            c = k0 != k1
            if np.any(c):
                level = np.maximum(k0[c], k1[c]) * 2 * np.pi - np.pi
                self.phase_x.append((off[ib[c]], iw[c], a0[c], level))
        # S = 1/(1+L), T = L/(1+L), S - T = (1-L)/(1+L): squared magnitudes in real arithmetic
        a = 1.0 + re
        d2 = a * a + im * im
        np.subtract(1.0, re, out=a)
        n2 = a * a + im * im
        with np.errstate(divide="ignore", invalid="ignore"):
            self.grid["peak"][sl] = np.sqrt(np.max(n2 / d2, axis=-1)) / 2.0      # max |S - T| / 2
            self.grid["peak_T"][sl] = np.sqrt(np.max(mag2 / d2, axis=-1))
            self.grid["peak_S"][sl] = 1.0 / np.sqrt(np.min(d2, axis=-1))

    @staticmethod
    def _join(parts, k):
        return [np.concatenate([p[i] for p in parts]) for i in range(k)]

    def result(self) -> dict:
        w, flat, nb = self.w, self.flat, self.n
        gm = np.full(nb, np.inf)
        gm_up = np.full(nb, np.inf)   # gain-increase margin (crossovers with |L| < 1)
        gm_down = np.full(nb, 0.0)    # gain-reduction margin (crossovers with |L| > 1)
        pm = np.full(nb, np.inf)
        wgc = np.full(nb, np.nan)
        wpc = np.full(nb, np.nan)
        if self.gain_x:
            ib, iw, fa = self._join(self.gain_x, 3)
            resp_at = _pointwise(flat, ib, flat.dt)

            def fg(wq):
                return np.log(np.abs(resp_at(wq)))
            with np.errstate(divide="ignore", invalid="ignore"):
                wc = _refine(fg, w[iw], w[iw + 1], fa)
                Lc = resp_at(wc)
                pmv = np.mod(np.degrees(np.angle(Lc)) + 360.0, 360.0) - 180.0
            sel = _first_smallest(ib, np.abs(pmv), np.abs(pmv) < np.inf)
            pm[ib[sel]], wgc[ib[sel]] = pmv[sel], wc[sel]
        if self.phase_x:
            ib, iw, ref_ph, level = self._join(self.phase_x, 4)
            resp_at = _pointwise(flat, ib, flat.dt)

            def fp(wq):
                a = np.angle(resp_at(wq))
                a = a + 2 * np.pi * np.round((ref_ph - a) / (2 * np.pi))
                return a - level
            wc = _refine(fp, w[iw], w[iw + 1], ref_ph - level)
            Lc = resp_at(wc)
            good = np.real(Lc) < 0
            with np.errstate(divide="ignore"):
                v = 1.0 / np.abs(Lc)
            sel = _first_smallest(ib, v, good & (v < np.inf))
            gm[ib[sel]], wpc[ib[sel]] = v[sel], wc[sel]
            up = good & (v > 1.0)
            np.minimum.at(gm_up, ib[up], v[up])
            down = good & ~(v > 1.0)
            np.maximum.at(gm_down, ib[down], v[down])
        peak = self.grid["peak"]
        with np.errstate(divide="ignore", invalid="ignore"):
            alpha = 1.0 / peak
            dgm = np.where(alpha < 2, 20 * np.log10((1 + alpha / 2) / (1 - alpha / 2)), np.inf)
            dpm = np.degrees(2 * np.arctan(alpha / 2))
            out = {"gain_margin": gm, "gain_margin_db": 20 * np.log10(gm),
                   "gain_increase_margin_db": 20 * np.log10(gm_up), "gain_reduction_margin_db": 20 * np.log10(gm_down),
                   "phase_margin_deg": pm, "gain_crossover_rad_s": wgc, "phase_crossover_rad_s": wpc,
                   "disk_margin_alpha": alpha, "disk_gain_margin_db": dgm, "disk_phase_margin_deg": dpm,
                   "peak_T": self.grid["peak_T"], "peak_S": self.grid["peak_S"]}
        return {k_: v.reshape(self.batch) if self.batch else v[0] for k_, v in out.items()}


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
           "characteristic_polynomial", "eval_on_grid", "member_blocks", "MarginAccumulator"]
