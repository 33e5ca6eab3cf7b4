"""Benchmark: a certified bracket on the global optimum of the QFT tuner's problem, computed
independently of the tuner by interval branch-and-bound, and the tuner's verified k_hf over it.

The problem bracketed is the tuner's own, relaxed so that every step is exact:

* the controller structure and box of the tuner (``optimize.qft_tuner.tuner_box``: the
  problem-scaled search box, roots >= ``min_root_rad_s`` and <= ``max_root_multiple`` × the
  highest design frequency), objective log k_hf;
* the plant set of the tuner's *last* round (its template and the worst-case plants it added);
* constraints: every spec's QFT bound at every design frequency and every per-plant dense-grid
  spec (|T|, |S|, |P·S|, |C·S|, tracking spread), of the continuous and (if tuned) the sampled
  loop, each met with the tuner's acceptance margin (0.01 dB; 0 where its requirement is
  reduced, the tracking band closing at DC), and two necessary conditions of a continuous
  nominal loop with its roots in the closed left half-plane (coefficient signs, Hurwitz Δ2,
  Δ3 >= 0). The tuner asks more of a design (a prefilter that meets TL <= |F·T| <= TU per plant,
  where this only asks the spread; nominal stability of both loops; its solver aims at 0.05 dB):
  the relaxation's optimum is a lower bound on any design the tuner accepts.

Branch-and-bound over boxes of θ = [log k, log z_i, log p_j] (real roots; the shipped structures):
for each box the realised controller C(jω) at every frequency is enclosed exactly factor by
factor (|jω + z| and arg(jω + z) are monotone in z; the sampled loop's Tustin image is the
continuous response at the warped frequency; the 20 Hz derivative filter of an improper-by-one
controller, C + k·s(F − 1), by a rectangle), the nominal loop's enclosure is tested against each
bound (piecewise linear in phase, as the tuner reads it) and each plant's loop against each
dense spec (exact extremes of |L| and |1 + L| over an annular sector). A box whose every point
violates one constraint is discarded; the others are split (longest side) best-first. The lower
end of the bracket is the smallest log k of any box not discarded; the upper end the best
feasible point found (box centres, exact margins of the relaxed problem) or the tuner's own
design. Required (issue 27): the tuner's verified k_hf <= 1.01 × the lower end.
"""
from __future__ import annotations

import itertools
import json
import os
import time

import numpy as np

NAME = "global_bracket"
PROBLEMS = ("paper", "paper_input_disturbance", "textbook_integrator", "textbook_lightly_damped",
            "textbook_wide_gain")
TOLERANCE = 1.01            # required: tuner k_hf <= TOLERANCE × lower end of the bracket
GAP = 1e-3                  # stop when upper/lower <= 1 + GAP
BATCH = 256                 # boxes split per step (2 × BATCH children evaluated at once)
MAX_BOXES = 400_000         # evaluation budget per problem (children), then the bracket as it stands
MAX_SECONDS = 600.0         # wall-time budget per problem (s), likewise


# ----------------------------------------------------------------------------- enclosures
def _sector_of_roots(structure, lo, hi, w):
    """Enclosure of the monic controller C(jω)/k over boxes: (log|·| lo, hi), (arg lo, hi), rad.
    lo, hi (B, n) boxes in θ; w (F,) rad/s -> each (B, F)."""
    import jax.numpy as jnp
    lay = {name: (c, m) for name, c, m in structure.layout()}
    for name in ("complex_zeros", "complex_poles", "lead_lag", "notch"):
        if lay[name][0]:
            raise NotImplementedError(f"global bracket: structures with {name} (only integrators and real roots)")
    w = jnp.asarray(w)[None, :]
    M_lo = jnp.zeros(lo.shape[:1] + w.shape[1:]) - structure.n_integrators * jnp.log(w)
    M_hi = M_lo
    P_lo = jnp.full_like(M_lo, -0.5 * np.pi * structure.n_integrators)
    P_hi = P_lo
    i = 1 if structure.has_gain else 0
    for name, sign in (("real_zeros", 1.0), ("real_poles", -1.0), ("hf_poles", -1.0)):
        for _ in range(lay[name][0]):
            za, zb = jnp.exp(lo[:, i:i + 1]), jnp.exp(hi[:, i:i + 1])
            ma, mb = 0.5 * jnp.log(w * w + za * za), 0.5 * jnp.log(w * w + zb * zb)
            pa, pb = jnp.arctan2(w, za), jnp.arctan2(w, zb)      # pa >= pb
            if sign > 0:
                M_lo, M_hi, P_lo, P_hi = M_lo + ma, M_hi + mb, P_lo + pb, P_hi + pa
            else:
                M_lo, M_hi, P_lo, P_hi = M_lo - mb, M_hi - ma, P_lo - pa, P_hi - pb
            i += 1
    return M_lo, M_hi, P_lo, P_hi


def _sector_to_rect(M_lo, M_hi, P_lo, P_hi):
    """Bounding rectangle (x lo, x hi, y lo, y hi) of {r e^{jθ}: log r in M, θ in P} (width < 2π)."""
    import jax.numpy as jnp
    r1, r2 = jnp.exp(M_lo), jnp.exp(M_hi)
    cands_x, cands_y = [], []
    for r in (r1, r2):
        for t in (P_lo, P_hi):
            cands_x.append(r * jnp.cos(t))
            cands_y.append(r * jnp.sin(t))
    x_lo, x_hi = jnp.min(jnp.stack(cands_x), 0), jnp.max(jnp.stack(cands_x), 0)
    y_lo, y_hi = jnp.min(jnp.stack(cands_y), 0), jnp.max(jnp.stack(cands_y), 0)
    k0 = jnp.ceil(P_lo / (0.5 * np.pi))
    for dk in range(5):                      # axis directions k·π/2 inside [P_lo, P_hi]
        k = k0 + dk
        t = k * 0.5 * np.pi
        inside = t <= P_hi
        km = jnp.mod(k, 4)
        x_hi = jnp.where(inside & (km == 0), jnp.maximum(x_hi, r2), x_hi)
        y_hi = jnp.where(inside & (km == 1), jnp.maximum(y_hi, r2), y_hi)
        x_lo = jnp.where(inside & (km == 2), jnp.minimum(x_lo, -r2), x_lo)
        y_lo = jnp.where(inside & (km == 3), jnp.minimum(y_lo, -r2), y_lo)
    return x_lo, x_hi, y_lo, y_hi


def _rect_to_sector(x_lo, x_hi, y_lo, y_hi):
    """Enclosing sector (log r lo, hi, θ lo, hi) of a rectangle; a rectangle holding 0 gives
    log r lo = -inf and θ over the full circle."""
    import jax.numpy as jnp
    dx = jnp.maximum(jnp.maximum(x_lo, -x_hi), 0.0)
    dy = jnp.maximum(jnp.maximum(y_lo, -y_hi), 0.0)
    rmin = jnp.sqrt(dx * dx + dy * dy)
    xs, ys = jnp.stack([x_lo, x_hi, x_lo, x_hi]), jnp.stack([y_lo, y_lo, y_hi, y_hi])
    rmax = jnp.sqrt(jnp.max(xs * xs + ys * ys, 0))
    centre = jnp.arctan2(0.5 * (y_lo + y_hi), 0.5 * (x_lo + x_hi))
    rel = jnp.angle(jnp.exp(1j * (jnp.arctan2(ys, xs) - centre[None])))
    holds0 = rmin <= 0.0
    P_lo = jnp.where(holds0, -np.pi, centre + jnp.min(rel, 0))
    P_hi = jnp.where(holds0, np.pi, centre + jnp.max(rel, 0))
    return jnp.log(jnp.maximum(rmin, 1e-300)), jnp.log(rmax), P_lo, P_hi, holds0


def controller_sector(structure, lo, hi, w, disc):
    """Enclosure of the realised controller k·C(jω) over boxes (B, n) at physical frequencies
    ``w``: (log|C| lo, hi, arg lo, hi (rad), full-circle flag), each (B, F)."""
    import jax.numpy as jnp
    w = np.asarray(w, float)
    wc = w if disc is None else disc.warp(w, np)
    M_lo, M_hi, P_lo, P_hi = _sector_of_roots(structure, lo, hi, wc)
    full = jnp.zeros(M_lo.shape, bool)
    m = -structure.relative_degree
    if disc is not None and m > 0 and disc.derivative_filter_hz is not None:
        s = 1j * wc
        wf = disc.filter_cutoff_rad_s
        F = wf / (s + wf)
        if disc.filter_mode == "error":
            M_lo, M_hi = M_lo + m * np.log(np.abs(F)), M_hi + m * np.log(np.abs(F))
            P_lo, P_hi = P_lo + m * np.angle(F), P_hi + m * np.angle(F)
        elif m == 1:        # C_real = k·(C_monic + s(F − 1)): the polynomial part's leading term is k·s
            d = s * (F - 1.0)
            x_lo, x_hi, y_lo, y_hi = _sector_to_rect(M_lo, M_hi, P_lo, P_hi)
            M_lo, M_hi, P_lo, P_hi, full = _rect_to_sector(x_lo + d.real, x_hi + d.real,
                                                           y_lo + d.imag, y_hi + d.imag)
        else:
            raise NotImplementedError("global bracket: derivative-mode realisation of a controller "
                                      "improper by more than one")
    g_lo, g_hi = (lo[:, :1], hi[:, :1]) if structure.has_gain else (0.0, 0.0)
    return M_lo + g_lo, M_hi + g_hi, P_lo, P_hi, full


def _interval_extremes(values, p0, step, a, b, full):
    """min and max over phase intervals [a, b] (deg, b - a < 360) of functions linear between
    the nodes of a periodic grid (``values`` (..., P) at p0 + k·step, last node = first + 360).
    a, b broadcast against values[..., 0]; ``full``: the whole circle."""
    import jax.numpy as jnp
    n = values.shape[-1]
    period = step * (n - 1)
    ext = jnp.concatenate([values, values[..., 1:]], -1)             # two periods
    nodes = p0 + step * jnp.arange(2 * n - 1)
    shift = jnp.floor((a - p0) / period) * period
    a2, b2 = a - shift, b - shift
    inside = (nodes >= a2[..., None]) & (nodes <= b2[..., None])

    def at(x):
        t = jnp.clip((x - p0) / step, 0.0, 2 * n - 2.000001)
        i = jnp.floor(t).astype(int)
        f = t - i
        return (jnp.take_along_axis(ext, i[..., None], -1)[..., 0] * (1 - f)
                + jnp.take_along_axis(ext, i[..., None] + 1, -1)[..., 0] * f)
    va, vb = at(a2), at(b2)
    vmin = jnp.minimum(jnp.minimum(va, vb), jnp.min(jnp.where(inside, ext, jnp.inf), -1))
    vmax = jnp.maximum(jnp.maximum(va, vb), jnp.max(jnp.where(inside, ext, -jnp.inf), -1))
    return (jnp.where(full, jnp.min(values, -1), vmin), jnp.where(full, jnp.max(values, -1), vmax))


def _one_plus_extremes(R_lo, R_hi, T_lo, T_hi, full):
    """(min, max) of |1 + r e^{jθ}| over r in [R_lo, R_hi], θ in [T_lo, T_hi] (rad)."""
    import jax.numpy as jnp
    # the angle of the sector closest to π and closest to 0 (mod 2π)
    def closest(target):
        k = jnp.round((0.5 * (T_lo + T_hi) - target) / (2 * np.pi))
        t = target + 2 * np.pi * k
        cand = jnp.stack([t - 2 * np.pi, t, t + 2 * np.pi])
        ins = (cand >= T_lo[None]) & (cand <= T_hi[None])
        any_in = jnp.any(ins, 0)
        # no multiple inside: the nearer end (by angular distance)
        da = jnp.abs(jnp.angle(jnp.exp(1j * (T_lo - target))))
        db = jnp.abs(jnp.angle(jnp.exp(1j * (T_hi - target))))
        end = jnp.where(da <= db, T_lo, T_hi)
        return jnp.where(any_in | full, target, end)
    c_far = jnp.cos(closest(np.pi))           # most negative cos over the sector
    c_near = jnp.cos(closest(0.0))            # most positive cos
    f = lambda r, c: jnp.sqrt(jnp.maximum(1.0 + r * r + 2.0 * r * c, 0.0))  # noqa: E731
    r_star = jnp.clip(-c_far, R_lo, R_hi)
    dmin = f(r_star, c_far)
    dmax = jnp.maximum(f(R_lo, c_near), f(R_hi, c_near))
    return dmin, dmax


def requirements(problem, margin_db: float) -> list[dict]:
    """Per loop, the margin (dB) each entry is asked for: ``margin_db`` (the tuner's target,
    ``SolverOptions.margin_db``, what its SLSQP polish asks of every entry) for the bounds and the
    dense entries with the full requirement, 0 for the entries whose requirement is reduced (the
    tracking band closing at DC): {"bounds": (S, K), "dense": [(F,) per kind]}, in the order of
    :func:`optimize.constraints.loop_constraints`."""
    req = np.asarray(problem.required, float)
    full = req >= req.max() - 1e-12
    out, i = [], 0
    for lp in problem.data:
        S, K = np.asarray(lp.bounds[0]).shape[:2]
        b = np.where(full[i:i + S * K], margin_db, 0.0).reshape(S, K)
        i += S * K
        dense = []
        for _ in lp.kinds:
            F = np.asarray(lp.w_dense).size
            dense.append(np.where(full[i:i + F], margin_db, 0.0))
            i += F
        i += 1                          # nominal stability
        out.append({"bounds": b, "dense": dense})
    assert i == req.size
    return out


def flat_requirements(req: list[dict]) -> np.ndarray:
    """:func:`requirements` as one vector in the entry order of ``constraint_fn`` (nominal
    stability: 0)."""
    return np.concatenate([np.concatenate([r["bounds"].ravel(), *r["dense"], [0.0]]) for r in req])


def gain_range_db(structure, problem, lo, hi, req=None):
    """The gain's contraction by the QFT bounds: for each box (B, n), the least and greatest
    20·log10 k (dB) that the bounds at the design frequencies leave to some point of the box.
    With L0 = k·C_monic·P0, every bound is a condition on 20·log10 k + c, c the box's range of
    20·log10|C_monic·P0|: a lower edge gives k >= ..., an upper edge k <= ..., a forbidden band an
    open interval of k excluded for every point of the box; the least k is the first one above the
    lower edges outside every band. Returns (g_lo, g_hi) (B,) dB; g_lo > g_hi: no point is left."""
    import jax.numpy as jnp
    ln10 = np.log(10.0)
    g_lo = 20.0 / ln10 * lo[:, 0]
    g_hi = 20.0 / ln10 * hi[:, 0]
    bands = []
    req = req or requirements(problem, 0.0)
    for lp, rq in zip(problem.data, req):
        r = jnp.asarray(rq["bounds"])[None]                                     # (1, S, K)
        # controller enclosure without its gain: the gain is the dimension being contracted
        lo0, hi0 = lo.at[:, 0].set(0.0), hi.at[:, 0].set(0.0)
        M_lo, M_hi, P_lo, P_hi, full = controller_sector(structure, lo0, hi0, np.asarray(lp.w_design), lp.disc)
        P0 = np.asarray(lp.Pe0_design)
        c_lo = (20.0 / ln10 * M_lo + 20 * np.log10(np.abs(P0))[None])[:, None, :]
        c_hi = (20.0 / ln10 * M_hi + 20 * np.log10(np.abs(P0))[None])[:, None, :]
        a = (jnp.degrees(P_lo) + np.degrees(np.angle(P0))[None])[:, None, :]
        b = (jnp.degrees(P_hi) + np.degrees(np.angle(P0))[None])[:, None, :]
        fq = full[:, None, :]
        p0, p1, n = lp.phase_span
        step = (p1 - p0) / (n - 1)
        LO, HI, BLO, BHI = (jnp.asarray(x)[None] for x in lp.bounds)            # (1, S, K, P)
        lo_min, _ = _interval_extremes(LO, p0, step, a, b, fq)
        _, hi_max = _interval_extremes(HI, p0, step, a, b, fq)
        _, blo_max = _interval_extremes(BLO, p0, step, a, b, fq)
        bhi_min, _ = _interval_extremes(BHI, p0, step, a, b, fq)
        g_lo = jnp.maximum(g_lo, jnp.max(lo_min + r - c_hi, (1, 2)))
        g_hi = jnp.minimum(g_hi, jnp.min(hi_max - r - c_lo, (1, 2)))
        bands.append(((blo_max - r - c_lo).reshape(lo.shape[0], -1), (bhi_min + r - c_hi).reshape(lo.shape[0], -1)))
    ba = jnp.concatenate([x[0] for x in bands], 1)          # excluded open intervals (ba, bb) of g
    bb = jnp.concatenate([x[1] for x in bands], 1)
    for _ in range(ba.shape[1]):       # each pass clears at least one band the least gain sat in
        inside = (ba < g_lo[:, None]) & (g_lo[:, None] < bb)
        g_lo = jnp.where(jnp.any(inside, 1), jnp.max(jnp.where(inside, bb, -jnp.inf), 1), g_lo)
    return g_lo, g_hi


def _imul(a_lo, a_hi, b_lo, b_hi):
    import jax.numpy as jnp
    c = jnp.stack([a_lo * b_lo, a_lo * b_hi, a_hi * b_lo, a_hi * b_hi])
    return jnp.min(c, 0), jnp.max(c, 0)


def _poly_of_roots(r_lo, r_hi):
    """Coefficient intervals (descending, leading 1) of ∏(s + r_i), r_i in [r_lo, r_hi] >= 0:
    each coefficient is an elementary symmetric polynomial, increasing in every root."""
    import jax.numpy as jnp
    B = r_lo.shape[0]
    lo, hi = jnp.ones((B, 1)), jnp.ones((B, 1))
    for i in range(r_lo.shape[1]):
        z = jnp.zeros((B, 1))
        lo = jnp.concatenate([lo, z], 1) + jnp.concatenate([z, lo * r_lo[:, i:i + 1]], 1)
        hi = jnp.concatenate([hi, z], 1) + jnp.concatenate([z, hi * r_hi[:, i:i + 1]], 1)
    return lo, hi


def unstable_boxes(structure, lp, lo, hi):
    """True where every point of the box gives a continuous nominal loop with a root in the open
    right half-plane: the characteristic polynomial c = d + k·n (d = d_C·d_P, n = n_C·n_P with
    the monic controller's coefficients enclosed by interval arithmetic, k the gain) fails a
    necessary condition of roots in the closed left half-plane: every coefficient of the leading
    one's sign, and (leading coefficient > 0) the Hurwitz determinants Δ2, Δ3, Δ4 >= 0 (the
    leading minors of H[i, j] = c_{2j−i+1}, c0 the leading coefficient; e.g. Δ2 = c1·c2 − c0·c3,
    Δ3 = c1·c2·c3 − c0·c3² − c1²·c4 + c0·c1·c5), each expanded over permutations as a polynomial
    in k with interval coefficients and bounded over the box's gain interval term by term."""
    import jax.numpy as jnp
    lay = {name: (c, m) for name, c, m in structure.layout()}
    B = lo.shape[0]
    nz = lay["real_zeros"][0]
    z_lo, z_hi = jnp.exp(lo[:, 1:1 + nz]), jnp.exp(hi[:, 1:1 + nz])
    idx = list(range(1 + nz, 1 + nz + lay["real_poles"][0])) + list(
        range(structure.n_params - lay["hf_poles"][0], structure.n_params))
    p_lo, p_hi = jnp.exp(lo[:, idx]), jnp.exp(hi[:, idx])
    n_lo, n_hi = _poly_of_roots(z_lo, z_hi)
    d_lo, d_hi = _poly_of_roots(p_lo, p_hi)
    ni = structure.n_integrators
    if ni:
        d_lo = jnp.concatenate([d_lo, jnp.zeros((B, ni))], 1)
        d_hi = jnp.concatenate([d_hi, jnp.zeros((B, ni))], 1)
    nP, dP = np.trim_zeros(np.asarray(lp.nP), "f"), np.trim_zeros(np.asarray(lp.dP), "f")

    def conv(a_lo, a_hi, c):       # interval polynomial times a constant polynomial
        deg = a_lo.shape[1] + c.size - 1
        o_lo, o_hi = jnp.zeros((B, deg)), jnp.zeros((B, deg))
        for j, cj in enumerate(c):
            t_lo, t_hi = (a_lo * cj, a_hi * cj) if cj >= 0 else (a_hi * cj, a_lo * cj)
            o_lo = o_lo.at[:, j:j + a_lo.shape[1]].add(t_lo)
            o_hi = o_hi.at[:, j:j + a_lo.shape[1]].add(t_hi)
        return o_lo, o_hi
    D_lo, D_hi = conv(d_lo, d_hi, dP)
    N_lo, N_hi = conv(n_lo, n_hi, nP)
    m = max(D_lo.shape[1], N_lo.shape[1])
    pad = lambda x: jnp.concatenate([jnp.zeros((B, m - x.shape[1])), x], 1)  # noqa: E731
    D_lo, D_hi, N_lo, N_hi = pad(D_lo), pad(D_hi), pad(N_lo), pad(N_hi)
    k1, k2 = jnp.exp(lo[:, :1]), jnp.exp(hi[:, :1])
    c_lo = D_lo + jnp.minimum(k1 * N_lo, k2 * N_lo)
    c_hi = D_hi + jnp.maximum(k1 * N_hi, k2 * N_hi)
    pos, neg = c_lo[:, 0] > 0, c_hi[:, 0] < 0
    bad = (pos & jnp.any(c_hi < 0, 1)) | (neg & jnp.any(c_lo > 0, 1))
    # Hurwitz determinants as polynomials in k with interval coefficients (k kept as one variable)
    def kp(i):                        # c_i = d_i + k·n_i
        return [(D_lo[:, i], D_hi[:, i]), (N_lo[:, i], N_hi[:, i])]

    def pmul(P, Q):
        out = [None] * (len(P) + len(Q) - 1)
        for a, pa in enumerate(P):
            for b, qb in enumerate(Q):
                t = _imul(pa[0], pa[1], qb[0], qb[1])
                out[a + b] = t if out[a + b] is None else (out[a + b][0] + t[0], out[a + b][1] + t[1])
        return out

    def padd(P, Q):
        n = max(len(P), len(Q))
        z = (jnp.zeros(B), jnp.zeros(B))
        P, Q = P + [z] * (n - len(P)), Q + [z] * (n - len(Q))
        return [(p[0] + q[0], p[1] + q[1]) for p, q in zip(P, Q)]

    def psub(P, Q):
        n = max(len(P), len(Q))
        z = (jnp.zeros(B), jnp.zeros(B))
        P, Q = P + [z] * (n - len(P)), Q + [z] * (n - len(Q))
        return [(p[0] - q[1], p[1] - q[0]) for p, q in zip(P, Q)]

    def sup(P):                       # upper bound over k in [k1, k2] (k > 0): each term at its larger end
        a, b = k1[:, 0], k2[:, 0]
        return sum(jnp.maximum(c[1] * a ** j, c[1] * b ** j) for j, c in enumerate(P))
    # leading coefficient > 0: every root in the closed left half-plane needs Δ_k >= 0 (limits of
    # the strictly stable polynomials' Δ_k > 0), k = 2 .. min(4, degree - 1)
    zero = [(jnp.zeros(B), jnp.zeros(B))]

    def entry(i, j):                  # Hurwitz matrix H[i, j] = c_{2j - i + 1} (0-based; 0 outside)
        q = 2 * j - i + 1
        return kp(q) if 0 <= q < m else zero
    for order in range(2, min(4, m - 2) + 1):
        det = None
        for perm in itertools.permutations(range(order)):
            term = entry(0, perm[0])
            for i in range(1, order):
                term = pmul(term, entry(i, perm[i]))
            if _perm_sign(perm) < 0:
                term = psub(zero, term)
            det = term if det is None else padd(det, term)
        bad = bad | (pos & (sup(det) < 0))
    return bad


def _perm_sign(perm) -> int:
    s, p = 1, list(perm)
    for i in range(len(p)):
        while p[i] != i:
            j = p[i]
            p[i], p[j] = p[j], p[i]
            s = -s
    return s


def infeasible_boxes(structure, problem, lo, hi, req=None):
    """(discarded, least log k): True where every point of the box (B, n) violates some
    constraint of the relaxed problem (each entry asked for its margin in ``req``, see
    :func:`requirements`; default 0 dB); the box's least log k left by the bounds (natural log)."""
    import jax.numpy as jnp
    ln10 = np.log(10.0)
    req = req or requirements(problem, 0.0)
    g_lo, g_hi = gain_range_db(structure, problem, lo, hi, req)
    out = g_lo > g_hi
    lo = lo.at[:, 0].set(jnp.maximum(lo[:, 0], g_lo * ln10 / 20.0))
    hi = hi.at[:, 0].set(jnp.minimum(hi[:, 0], g_hi * ln10 / 20.0))
    hi = jnp.maximum(lo, hi)
    for lp, rq in zip(problem.data, req):
        disc = lp.disc
        if disc is None:
            out = out | unstable_boxes(structure, lp, lo, hi)
        # --- dense-grid per-plant specs
        wd = np.asarray(lp.w_dense)
        C_lo, C_hi, Q_lo, Q_hi, cfull = controller_sector(structure, lo, hi, wd, disc)
        Pe = np.asarray(lp.Pe_dense)                                          # (N, F)
        R_lo = jnp.exp(C_lo[:, None, :]) * np.abs(Pe)[None]
        R_hi = jnp.exp(C_hi[:, None, :]) * np.abs(Pe)[None]
        T_lo = Q_lo[:, None, :] + np.angle(Pe)[None]
        T_hi = Q_hi[:, None, :] + np.angle(Pe)[None]
        fullN = jnp.broadcast_to(cfull[:, None, :], R_lo.shape)
        dmin, dmax = _one_plus_extremes(R_lo, R_hi, T_lo, T_hi, fullN)
        db = lambda x: 20.0 * jnp.log10(jnp.maximum(x, 1e-300))  # noqa: E731
        l1_max, l1_min = db(dmax), db(dmin)
        for kind, mask, wdb, r in zip(lp.kinds, lp.masks, lp.weights_db, rq["dense"]):
            mask = jnp.asarray(mask)
            wdb = jnp.asarray(wdb)
            r = jnp.asarray(r)
            if kind == "tracking":        # spread max_i |T_i| − min_i |T_i| (dB) <= allowed
                t_lo = db(R_lo) - l1_max
                t_hi = db(R_hi) - l1_min
                spread_min = jnp.max(t_lo, 1) - jnp.min(t_hi, 1)
                bad = mask[None] & (spread_min > (wdb[0] - wdb[1] - r)[None])
            else:
                if kind == "stability":
                    v_min = db(R_lo) - l1_max
                elif kind == "output_disturbance":
                    v_min = -l1_max
                elif kind == "input_disturbance":
                    v_min = jnp.asarray(lp.Pdb_dense)[None] - l1_max
                elif kind == "control_effort":
                    v_min = db(jnp.exp(C_lo))[:, None, :] - l1_max
                else:
                    raise NotImplementedError(f"global bracket: dense spec kind {kind!r}")
                bad = mask[None] & jnp.any(v_min > (wdb - r)[None, None, :], 1)
            out = out | jnp.any(bad, -1)
    return out, lo[:, 0]


# ----------------------------------------------------------------------------- branch and bound
def ordered_pairs(structure) -> list[tuple[int, int]]:
    """Index pairs (i, i+1) of interchangeable roots (same block): boxes with θ_i > θ_{i+1}
    everywhere repeat a box with the two swapped and are discarded."""
    pairs, i = [], 0
    for name, c, m in structure.layout():
        if name in ("real_zeros", "real_poles", "hf_poles"):
            pairs += [(i + k, i + k + 1) for k in range(c - 1)]
        i += c * m
    return pairs


def real_root_dims(structure) -> np.ndarray:
    """Bool per θ entry: the log-frequency of a real zero or pole."""
    out = []
    for name, c, m in structure.layout():
        out += [name in ("real_zeros", "real_poles", "hf_poles")] * (c * m)
    return np.asarray(out, bool)


def split_smear(lo: np.ndarray, hi: np.ndarray, scale: np.ndarray, root_dims: np.ndarray,
                w_min: float) -> np.ndarray:
    """Per box and side: the side's width (relative to the initial box) times the most that
    log(jω + z) moves per unit of log z at any problem frequency ω >= ``w_min`` inside the box,
    |z / (jω + z)| <= z / sqrt(w_min² + z²) at the box's largest z (1 for every other entry). A root
    far below every frequency moves nothing: the bisection splits where the enclosures widen
    instead of slicing a continuum of equivalent designs (any choice of side keeps the bracket
    certified; this one only makes it converge sooner)."""
    w = (hi - lo) / scale
    ratio = w_min * np.exp(-np.clip(hi, -700.0, 700.0))        # w_min / z
    sens = np.where(root_dims[None], 1.0 / np.hypot(1.0, ratio), 1.0)
    return w * sens


def branch_and_bound(structure, problem, lo0, hi0, ub_log_gain: float, gap: float = GAP,
                     max_boxes: int = MAX_BOXES, batch: int = BATCH, progress=None, margin_db: float = 0.0,
                     max_seconds: float = MAX_SECONDS) -> dict:
    """Certified bracket [lower, upper] on min k_hf over the box (lo0, hi0) subject to the relaxed
    problem, every entry asked for ``margin_db`` (:func:`requirements`); ``ub_log_gain``: log k
    of a known feasible point (the upper end to start from)."""
    import jax
    import jax.numpy as jnp

    from optimize.constraints import constraint_fn

    n = lo0.size
    pairs = ordered_pairs(structure)
    cfn = constraint_fn(structure, None)
    data = problem.data
    req = requirements(problem, margin_db)
    # the exact margins of a candidate minus what each entry is asked (nominal stability: >= 0)
    flat_req = jnp.asarray(flat_requirements(req))

    @jax.jit
    def evaluate(lo, hi):
        bad, g_lo = infeasible_boxes(structure, problem, lo, hi, req)
        for i, j in pairs:
            bad = bad | (lo[:, i] > hi[:, j])
        lo = lo.at[:, 0].set(g_lo)
        centre = 0.5 * (lo + hi)
        # candidates for the upper end: the centre, and the centre's shape at the least gain
        cand = jnp.concatenate([centre, centre.at[:, 0].set(g_lo)])
        margin = jax.vmap(lambda th: jnp.min(cfn(th, data) - flat_req))(cand)
        return bad, g_lo, cand, margin

    t0 = time.perf_counter()
    ub = float(ub_log_gain)
    ub_theta = None
    los, his = lo0[None].copy(), hi0[None].copy()
    los[:, 0] = lo0[0]
    his[:, 0] = min(hi0[0], ub)
    evaluated, steps = 0, 0
    scale = np.maximum(hi0 - lo0, 1e-12)
    root_dims = real_root_dims(structure)
    w_min = min(float(np.min(np.concatenate([np.ravel(lp.w_dense), np.ravel(lp.w_design)]))) for lp in data)
    while los.shape[0]:
        lb = float(los[:, 0].min())
        if ub - lb <= np.log1p(gap) or evaluated >= max_boxes or time.perf_counter() - t0 > max_seconds:
            break
        order = np.argsort(los[:, 0], kind="stable")
        take, rest = order[:batch], order[batch:]
        L, H = los[take], his[take]
        # split the side of largest smear (width x how much the loop can move along it), halving it
        k = np.argmax(split_smear(L, H, scale, root_dims, w_min), 1)
        mid = 0.5 * (L[np.arange(L.shape[0]), k] + H[np.arange(L.shape[0]), k])
        L2, H2 = L.copy(), H.copy()
        H1 = H.copy()
        H1[np.arange(L.shape[0]), k] = mid
        L2[np.arange(L.shape[0]), k] = mid
        cl, ch = np.concatenate([L, L2]), np.concatenate([H1, H2])
        m = cl.shape[0]
        pad = 2 * batch - m
        if pad:
            cl, ch = np.concatenate([cl, np.repeat(cl[-1:], pad, 0)]), np.concatenate([ch, np.repeat(ch[-1:], pad, 0)])
        bad, g_lo, cand, marg = (np.asarray(x) for x in evaluate(jnp.asarray(cl), jnp.asarray(ch)))
        sel = np.concatenate([np.arange(m), 2 * batch + np.arange(m)])     # the unpadded rows
        cand, marg = cand[sel], marg[sel]
        g = cand[:, 0]
        bad, g_lo, cl, ch = bad[:m], g_lo[:m], cl[:m], ch[:m]
        cl[:, 0] = np.maximum(cl[:, 0], g_lo)
        evaluated += m
        steps += 1
        feas = marg >= 0
        if np.any(feas):
            j = int(np.argmin(np.where(feas, g, np.inf)))
            if g[j] < ub:
                ub, ub_theta = float(g[j]), cand[j]
        keep = ~bad & (cl[:, 0] < ub)
        ch[:, 0] = np.minimum(ch[:, 0], ub)
        los = np.concatenate([los[rest], cl[keep]])
        his = np.concatenate([his[rest], ch[keep]])
        if progress is not None and steps % 20 == 0:
            progress(f"{steps} steps, {evaluated} boxes, {los.shape[0]} open, gap x{np.exp(ub - lb):.5f}")
    lb = float(los[:, 0].min()) if los.shape[0] else ub
    return {"lower_hf_gain": float(np.exp(min(lb, ub))), "upper_hf_gain": float(np.exp(ub)),
            "gap": float(np.exp(ub - min(lb, ub))), "converged": bool(ub - min(lb, ub) <= np.log1p(gap)),
            "boxes_evaluated": int(evaluated), "steps": steps, "open_boxes": int(los.shape[0]),
            "upper_theta": None if ub_theta is None else ub_theta.tolist(),
            "lowest_open_boxes": [{"lo": los[i].tolist(), "hi": his[i].tolist()}
                                  for i in np.argsort(los[:, 0])[:5]] if los.shape[0] else [],
            "wall_time_s": time.perf_counter() - t0, "parameters": n, "required_margin_db": margin_db}


# ----------------------------------------------------------------------------- per problem
def bracket_problem(name: str, quick: bool = False, progress=None) -> dict:
    """Tune ``name`` (a shipped config), then bracket its relaxed problem's optimum."""
    import jax.numpy as jnp

    import qftjax
    qftjax.enable_x64()
    from optimize.constraints import build_problem, constraint_fn
    from optimize.qft_tuner import options_from_config, tune, tuner_box
    from qftjax.uncertainty import bucket_size, n_samples, pad_samples
    from sims.study import load_study
    cfg = load_study(name).problem
    tune_table = cfg.tune or {"integrators": 1, "real_zeros": 2, "prefilter": {"real_zeros": 2, "real_poles": 2}}
    structure, opts = options_from_config(cfg, tune_table)
    t0 = time.perf_counter()
    res = tune(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, structure, opts, progress=False,
               reference=(cfg.controller, cfg.prefilter))
    t_tune = time.perf_counter() - t0
    samples = res.samples
    problem = build_problem(structure, cfg.plant, list(cfg.specs),
                            pad_samples(samples, bucket_size(n_samples(samples))), cfg.frequencies_rad_s,
                            opts.discrete, opts.n_dense, prefilter=None, tracking_margin_db=opts.tracking_margin_db)
    lo, hi = tuner_box(structure, None, cfg.plant.nominal(), cfg.frequencies_rad_s, opts)
    th = np.asarray(res.theta, float)
    # the tuner's acceptance: every entry at least its requirement (optimize.constraints:
    # REQUIRED_FRACTION_DB / 2 = 0.01 dB; its solver aims at SolverOptions.margin_db = 0.05 dB but
    # accepts a point from 0.01 dB), so the bracket bounds whatever design the tuner can return
    margin_db = float(np.max(problem.required))
    req = requirements(problem, margin_db)
    flat_req = flat_requirements(req)
    tuner_margin = float(np.min(np.asarray(constraint_fn(structure, None)(jnp.asarray(th), problem.data)) - flat_req))
    ub0 = float(np.log(res.hf_gain)) if tuner_margin >= -1e-9 else float(hi[0])   # (the lower end holds either way)
    bb = branch_and_bound(structure, problem, lo, hi, ub0, max_boxes=40_000 if quick else MAX_BOXES,
                          progress=progress, margin_db=margin_db, max_seconds=120.0 if quick else MAX_SECONDS)
    ratio = res.hf_gain / bb["lower_hf_gain"]
    return {"problem": name, "structure": structure.to_dict(), "box": {"lo": lo.tolist(), "hi": hi.tolist()},
            "max_root_multiple": opts.max_root_multiple,
            "n_plants": n_samples(samples), "n_constraints": int(problem.required.size),
            "tuner": {"hf_gain": res.hf_gain, "verified": bool(res.passed), "status": res.status,
                      "wall_time_s": t_tune, "controller": structure.describe(res.theta),
                      "relaxed_min_margin_db": tuner_margin},
            "bracket": bb, "tuner_over_lower": ratio, "within_tolerance": bool(res.passed and ratio <= TOLERANCE)}


def run(quick: bool = False, progress=None) -> dict:
    """Every shipped problem (``quick``: the two three-parameter textbook problems, 40 000 boxes
    each); ``qftjax bench`` writes the JSON."""
    names = PROBLEMS[2:4] if quick else PROBLEMS
    results = []
    for p in names:
        r = bracket_problem(p, quick=quick, progress=progress)
        results.append(r)
        if progress is not None:
            progress(f"{p}: tuner {r['tuner']['hf_gain']:.6g}, bracket [{r['bracket']['lower_hf_gain']:.6g}, "
                     f"{r['bracket']['upper_hf_gain']:.6g}], ratio {r['tuner_over_lower']:.5f}")
    return {"name": NAME, "quick": quick, "tolerance": TOLERANCE, "gap": GAP, "problems": results,
            "all_within_tolerance": all(r["within_tolerance"] for r in results),
            "load_average": [round(x, 2) for x in os.getloadavg()], "cpu_count": os.cpu_count(),
            "definition": (__doc__ or "").split("\n\n")[0]}


if __name__ == "__main__":
    import sys
    print(json.dumps(run(quick="--quick" in sys.argv, progress=lambda m: print(m, file=sys.stderr, flush=True)),
                     indent=1, default=float))
