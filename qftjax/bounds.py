"""QFT bounds on the nominal loop L0 = G·P0 in the Nichols plane.

At each design frequency ω_k and nominal-loop phase φ on a grid, the bound is the set of nominal
loop magnitudes |L0| (dB) for which a spec holds for *every* template point. Each set is stored as

    allowed = [lo_db, hi_db]  minus the open forbidden band (band_lo_db, band_hi_db)

which covers upper bounds, lower bounds, two-piece bounds (a forbidden band) and empty sets
(lo > hi: no nominal magnitude works at that phase). ``±BIG_DB`` marks "no bound".

Every spec asks max over the template of |f(L_i)| (f = T, S, P·S or G·S, all analytic in L_i)
to stay below a weight, so by the maximum modulus principle only the outline of a connected
template matters: templates larger than ``max_points`` are reduced to their Nichols outline first
(:func:`reduce_template`; ``max_points=None`` keeps every point).

Per-point specs (stability, output/input disturbance, control effort) are exact: with
x = |L0|·ρ_i and ψ = φ + θ_i for template point P_i/P_0 = ρ_i·e^{jθ_i}, each spec is a quadratic
inequality a·x² + b·x + c ≤ 0 solved in closed form. The per-point forbidden bands are merged into
one band per phase (their hull: conservative, and exact whenever they overlap, as they do for
templates of connected parameter boxes). Tracking bounds the spread max_i|T_i| / min_i|T_j| by
|TU|/|TL| exactly (no magnitude scan): every ordered pair of template points forbids one bounded
interval of |L0|, the roots of a quadratic (:func:`tracking_bounds`); the lower bound is the exact
end of the union's component reaching |L0| = 0, the band the hull of the rest. It runs on the
template reduced to its Nichols outline when it has more than ``max_tracking_points`` points.
Only pairs whose "min |T|" point is a vertex of the convex hull of the inverted template
{P_0/P_j} can be binding, so the pairs are restricted to those (an exact reduction, proved in
:func:`tracking_bounds`; O(R·H) pairs per phase, H the hull size, instead of O(R²)).

Speed: all per-point specs run in one fused kernel (one sweep over points × phases, cos(φ + θ)
by angle addition from host-precomputed cos/sin, the four min/max in one variadic reduction);
repeated template points are dropped first (exact).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import cast

import jax
import jax.numpy as jnp
import numpy as np

from qftjax import require_x64
from qftjax.errors import QFTInputError
from qftjax.specs import Spec
from qftjax.templates import Template

BIG_DB = 1000.0
LOG10 = np.log(10.0)


@dataclass(frozen=True)
class Bounds:
    """Per-spec and composite bounds. Arrays are (S, K, P): spec, frequency, phase."""

    omegas: np.ndarray
    phases_deg: np.ndarray
    spec_names: tuple[str, ...]
    lo_db: np.ndarray
    hi_db: np.ndarray
    band_lo_db: np.ndarray
    band_hi_db: np.ndarray
    meta: dict = field(default_factory=dict)

    # --------------------------------------------------------------- composite view
    @property
    def composite_lo_db(self) -> np.ndarray:
        return np.max(self.lo_db, axis=0)

    @property
    def composite_hi_db(self) -> np.ndarray:
        return np.min(self.hi_db, axis=0)

    def allowed(self, k: int, phase_deg, mag_db, spec: int | None = None) -> np.ndarray:
        """Whether nominal-loop points (phase on the grid, any magnitude) are inside the bound."""
        p = np.searchsorted(self.phases_deg, phase_deg)
        sl = slice(None) if spec is None else slice(spec, spec + 1)
        m = np.asarray(mag_db)[..., None]
        lo, hi = self.lo_db[sl, k, p], self.hi_db[sl, k, p]
        blo, bhi = self.band_lo_db[sl, k, p], self.band_hi_db[sl, k, p]
        ok = (m >= lo.T) & (m <= hi.T) & ~((m > blo.T) & (m < bhi.T))
        return np.all(ok, axis=-1)

    def infeasible(self) -> list[dict]:
        """Frequencies where no nominal magnitude works at some (or every) phase."""
        out = []
        lo, hi = self.composite_lo_db, self.composite_hi_db
        band_cover = np.any((self.band_lo_db <= lo[None]) & (self.band_hi_db >= hi[None]), axis=0)
        empty = (lo > hi) | band_cover
        for k, w in enumerate(self.omegas):
            if np.any(empty[k]):
                out.append({"omega_rad_s": float(w), "n_empty_phases": int(empty[k].sum()),
                            "all_phases_empty": bool(np.all(empty[k])),
                            "blocking_specs": [self.spec_names[s] for s in range(len(self.spec_names))
                                               if np.any(self.lo_db[s, k] > self.hi_db[s, k])]})
        return out

    def to_json(self) -> dict:
        def clean(a):
            a = np.asarray(a, float)
            return np.where(np.abs(a) >= BIG_DB, np.nan, a).round(6).tolist()

        freqs = []
        for k, w in enumerate(self.omegas):
            freqs.append({
                "omega_rad_s": float(w),
                "composite": {"lo_db": clean(self.composite_lo_db[k]), "hi_db": clean(self.composite_hi_db[k])},
                "specs": {n: {"lo_db": clean(self.lo_db[s, k]), "hi_db": clean(self.hi_db[s, k]),
                              "band_lo_db": clean(self.band_lo_db[s, k]), "band_hi_db": clean(self.band_hi_db[s, k])}
                          for s, n in enumerate(self.spec_names)},
            })
        return {"phases_deg": np.asarray(self.phases_deg).tolist(), "spec_names": list(self.spec_names),
                "null_means": "no bound on that side (lo: none below, hi: none above, band: no forbidden band)",
                "allowed_set": "lo_db <= |L0| <= hi_db and not band_lo_db < |L0| < band_hi_db",
                "frequencies": freqs, "infeasible": self.infeasible(), **self.meta}


def phase_grid(step_deg: float = 1.0, lo_deg: float = -360.0, hi_deg: float = 0.0) -> np.ndarray:
    if not (step_deg > 0 and np.isfinite(step_deg)):
        raise QFTInputError("design.phase_step_deg", step_deg, "a step > 0 degrees")
    n = int(round((hi_deg - lo_deg) / step_deg)) + 1
    return np.linspace(lo_deg, hi_deg, n)


# ------------------------------------------------------------------- per-point kernels
def _quadratic_allowed(a, b, c):
    """Allowed x > 0 of a·x² + b·x + c <= 0, as (lo, hi, band_lo, band_hi, empty) in x.

    a > 0: allowed [r1, r2] (empty if no real roots); a < 0: forbidden band (r1, r2); a = 0 is
    treated as a tiny positive or negative ``a`` (a measure-zero case)."""
    a = jnp.where(a == 0, 1e-300, a)
    disc = b * b - 4.0 * a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    q = -0.5 * (b + jnp.where(b >= 0, sq, -sq))
    q = jnp.where(q == 0, -1e-300, q)
    ra, rb = q / a, c / q
    r1, r2 = jnp.minimum(ra, rb), jnp.maximum(ra, rb)
    pos = a > 0
    real = disc >= 0
    lo = jnp.where(pos, jnp.maximum(r1, 0.0), 0.0)
    hi = jnp.where(pos, r2, jnp.inf)
    empty = pos & (~real | (r2 <= 0))
    has_band = ~pos & (disc > 0) & (r2 > 0)
    blo = jnp.where(has_band, jnp.maximum(r1, 0.0), 0.0)
    bhi = jnp.where(has_band, r2, 0.0)
    return lo, hi, blo, bhi, empty


def _db(x):
    return 20.0 * jnp.log10(x)


def _point_coeffs(kind: str, W, xc, pim):
    """Coefficients (a, b, c) in x = |L0|·ρ_i; ``xc`` = cos ψ; ``pim`` = |P_i|."""
    W2 = W * W
    if kind == "stability":
        return 1.0 - W2, -2.0 * W2 * xc, -W2 + 0.0 * xc
    if kind == "output_disturbance":
        return -W2 + 0.0 * xc, -2.0 * W2 * xc, 1.0 - W2 + 0.0 * xc
    if kind == "input_disturbance":
        return -W2 + 0.0 * xc, -2.0 * W2 * xc, pim * pim - W2 + 0.0 * xc
    if kind == "control_effort":
        return 1.0 / (pim * pim) - W2 + 0.0 * xc, -2.0 * W2 * xc, -W2 + 0.0 * xc
    raise AssertionError(kind)


def _point_prep(kinds, W, rho, theta, pim):
    """Host-side, phase-independent arrays of the fused per-point kernel, each (S, K, N).

    With β = −W²·cos ψ = cos φ·bc − sin φ·bs (angle addition: no trigonometry per phase and
    point) the quadratic of :func:`_point_coeffs` is a·x² + 2β·x + c; the kernel works with its
    quarter discriminant β² − ac and roots already divided by ρ_i (``ia`` = 1/(a·ρ_i),
    ``cr`` = c/ρ_i), i.e. directly in |L0|. a = 0 is replaced by 1e-300 as in
    :func:`_quadratic_allowed`."""
    W2 = (np.asarray(W, float) ** 2)[:, :, None]                                    # (S, K, 1)
    p2 = (pim * pim)[None]
    a = np.empty((len(kinds),) + rho.shape)
    c = np.empty_like(a)
    for s, kind in enumerate(kinds):
        w2 = W2[s]
        a[s], c[s] = {"stability": (1.0 - w2, -w2), "output_disturbance": (-w2, 1.0 - w2),
                      "input_disturbance": (-w2, p2[0] - w2),
                      "control_effort": (1.0 / p2[0] - w2, -w2)}[kind]
    a = np.where(a == 0, 1e-300, a)
    ir = (1.0 / rho)[None]
    return (-W2 * np.cos(theta)[None], -W2 * np.sin(theta)[None], a * c, (1.0 / a) * ir, c * ir, a > 0)


_RED_INIT = (-np.inf, np.inf, np.inf, -np.inf)


def _red4(x, y):
    return (jnp.maximum(x[0], y[0]), jnp.minimum(x[1], y[1]), jnp.minimum(x[2], y[2]), jnp.maximum(x[3], y[3]))


def _db_or(x, at_zero, at_inf):
    ok = (x > 0) & jnp.isfinite(x)
    return jnp.where(ok, _db(jnp.where(ok, x, 1.0)), jnp.where(x <= 0, at_zero, at_inf))


@jax.jit
def _point_kernel(cph, sph, bc, bs, ac, ia, cr, pos, applies):
    """All per-point specs in one pass. cph, sph: (P,) cos/sin of the phase grid; the other
    arrays (S, K, N) from :func:`_point_prep`; applies (S, K). Returns lo, hi, band_lo, band_hi
    in dB, each (S, K, P). Same closed form and reductions as :func:`_quadratic_allowed` +
    :func:`point_spec_bounds` of old (a·x² + b·x + c with b = 2β), the four reductions over the
    template points done in one variadic reduction (one sweep, no recomputation)."""
    S, K, N = bc.shape

    def row(a):
        bc, bs, ac, ia, cr, pos = (x[None, :] for x in a)                         # (1, N)
        beta = cph[:, None] * bc - sph[:, None] * bs                              # (P, N)
        disc = beta * beta - ac
        sq = jnp.sqrt(jnp.maximum(disc, 0.0))
        q = -(beta + jnp.where(beta >= 0, sq, -sq))
        q = jnp.where(q == 0, -1e-300, q)
        ra, rb = q * ia, cr / q
        r1, r2 = jnp.minimum(ra, rb), jnp.maximum(ra, rb)
        empty = pos & ((disc < 0) | (r2 <= 0))
        has = ~pos & (disc > 0) & (r2 > 0)
        lo = jnp.where(empty, jnp.inf, jnp.where(pos, jnp.maximum(r1, 0.0), 0.0))
        hi = jnp.where(empty, 0.0, jnp.where(pos, r2, jnp.inf))
        blo = jnp.where(has, jnp.maximum(r1, 0.0), jnp.inf)
        bhi = jnp.where(has, r2, 0.0)
        return jax.lax.reduce((lo, hi, blo, bhi), _RED_INIT, _red4, (1,))

    flat = tuple(x.reshape(S * K, N) for x in (bc, bs, ac, ia, cr, pos))
    LO, HI, BLO, BHI = (x.reshape(S, K, -1) for x in jax.lax.map(row, flat))
    LO, HI = _db_or(LO, -BIG_DB, BIG_DB), _db_or(HI, -BIG_DB, BIG_DB)
    no_band = ~(BLO < BHI)
    BLO = jnp.where(no_band, -BIG_DB, _db_or(BLO, -BIG_DB, BIG_DB))
    BHI = jnp.where(no_band, -BIG_DB, _db_or(BHI, -BIG_DB, BIG_DB))
    ap = applies[:, :, None]
    return (jnp.where(ap, LO, -BIG_DB), jnp.where(ap, HI, BIG_DB),
            jnp.where(ap, BLO, -BIG_DB), jnp.where(ap, BHI, -BIG_DB))


def unique_padded(keep, multiple: int = 32):
    """Per row of ``keep`` (K, n) its distinct indices, each row padded to a common width (a
    multiple of ``multiple``, at most n rounded up) by repeating its own indices. A repeated
    template point changes no bound (min/max/union over the points), so this is exact."""
    rows = [np.unique(k) for k in keep]
    width = max(len(r) for r in rows)
    width = min(-(-width // multiple) * multiple, -(-keep.shape[1] // 8) * 8)
    return np.stack([np.resize(r, width) for r in rows])


def _point_specs(kinds, W, applies, rho, theta, pim, keep, phases_rad):
    """Bounds (4 × (S, K, P), dB) of the per-point specs ``kinds`` (weights W (S, K), applies
    (S, K)) on the template points ``keep`` (K, n) (duplicates removed first: exact)."""
    keep = unique_padded(keep)
    take = lambda a: np.take_along_axis(a, keep, 1)
    pre = _point_prep(kinds, W, take(rho), take(theta), take(pim))
    return _point_kernel(jnp.asarray(np.cos(phases_rad)), jnp.asarray(np.sin(phases_rad)),
                         *(jnp.asarray(x) for x in pre), jnp.asarray(applies))


def point_spec_bounds(kind: str, rho, theta, pim, W, applies, phases_rad):
    """Bounds of one per-point spec. rho, theta, pim: (K, N); W, applies: (K,); phases: (P,).

    Returns lo, hi, band_lo, band_hi in dB, each (K, P). The per-point limits are reduced in
    linear nominal-loop magnitude (x/ρ_i); logarithms are taken of the (K, P) results only.
    (Runs the fused kernel :func:`_point_kernel` with one spec.)"""
    out = _point_specs([kind], np.asarray(W, float)[None], np.asarray(applies)[None], np.asarray(rho, float),
                       np.asarray(theta, float), np.asarray(pim, float),
                       np.tile(np.arange(np.shape(rho)[1]), (np.shape(rho)[0], 1)), np.asarray(phases_rad, float))
    return tuple(o[0] for o in out)


# ------------------------------------------------------------------- outline reduction
def _extremes(key, val, nbins):
    """Per bin of ``key`` (nbins equal bins over its range), the indices of min and max ``val``."""
    n = key.size
    span = key.max() - key.min()
    b = np.minimum(((key - key.min()) / (span if span > 0 else 1.0) * nbins).astype(int), nbins - 1)
    order = np.lexsort((val, b))
    bs = b[order]
    first = order[np.searchsorted(bs, np.arange(nbins), side="left").clip(0, n - 1)]
    last = order[(np.searchsorted(bs, np.arange(nbins), side="right") - 1).clip(0, n - 1)]
    return np.concatenate([first, last])


def _extremes_rows(key, val, nbins):
    """:func:`_extremes` of every row of ``key``, ``val`` (K, n) at once, without sorting:
    identical indices (ties: first = smallest index, last = largest; an empty bin takes the
    first of the next non-empty bin / the last of the previous one, as the searchsorted of
    :func:`_extremes` does)."""
    K, n = key.shape
    if not (np.all(np.isfinite(key)) and np.all(np.isfinite(val))):
        return np.stack([_extremes(key[k], val[k], nbins) for k in range(K)])
    kmin = key.min(1, keepdims=True)
    span = key.max(1, keepdims=True) - kmin
    b = np.minimum(((key - kmin) / np.where(span > 0, span, 1.0) * nbins).astype(int), nbins - 1)
    g = (b + nbins * np.arange(K)[:, None]).ravel()
    v = val.ravel()
    G = K * nbins
    idx = np.tile(np.arange(n), K)
    mn = np.full(G, np.inf)
    np.minimum.at(mn, g, v)
    mx = np.full(G, -np.inf)
    np.maximum.at(mx, g, v)
    first = np.full(G, n)
    s = v == mn[g]
    np.minimum.at(first, g[s], idx[s])
    last = np.full(G, -1)
    s = v == mx[g]
    np.maximum.at(last, g[s], idx[s])
    first, last = first.reshape(K, nbins), last.reshape(K, nbins)
    ne = first < n
    ar = np.arange(nbins)
    nxt = np.minimum.accumulate(np.where(ne, ar, nbins)[:, ::-1], axis=1)[:, ::-1]
    prv = np.maximum.accumulate(np.where(ne, ar, -1), axis=1)
    kk = np.arange(K)
    top = last[kk, np.max(np.where(ne, ar, -1), 1)][:, None]      # order[n - 1]
    bot = first[kk, np.min(np.where(ne, ar, nbins), 1)][:, None]  # order[0]
    ff = np.where(nxt < nbins, first[kk[:, None], np.minimum(nxt, nbins - 1)], top)
    lf = np.where(prv >= 0, last[kk[:, None], np.maximum(prv, 0)], bot)
    return np.concatenate([ff, lf], 1)


def _outline(phase, logmag, max_points: int) -> np.ndarray:
    K, N = phase.shape
    if N <= max_points:
        return np.tile(np.arange(N), (K, 1))
    nb = max(max_points // 4, 1)
    return np.concatenate([_extremes_rows(phase, logmag, nb), _extremes_rows(logmag, phase, nb)], 1)


def reduce_template(rel: np.ndarray, max_points: int) -> np.ndarray:
    """Indices of the template points kept for the tracking scan: the outline of each frequency's
    template in the Nichols plane, as the extreme-magnitude points of max_points/4 phase columns
    and the extreme-phase points of max_points/4 magnitude rows. |T| = |L/(1+L)| is analytic in L,
    so its extremes over a connected template lie on the outline (maximum modulus principle)."""
    return _outline(np.angle(rel), np.log(np.abs(rel)), max_points)


# ------------------------------------------------------------------- tracking
EDGE_REL = 1e-9  # relative widening of computed tracking edges (x), towards the forbidden side


def tracking_pair_coeffs(r, d2):
    """Phase-independent coefficients of the pair inequalities |T_i|² − d2·|T_j|² ≤ 0, multiplied
    out by |1 + L_i|²·|1 + L_j|²/x² (x = |L0| > 0, c_i = cos(φ + θ_i)):

        −na·x² + b·x + cc ≤ 0,   na = r_i² r_j² (d2 − 1),  b = u·c_j − v·c_i,  cc = r_i² − d2·r_j²,
        u = 2 r_i² r_j,  v = 2 d2 r_i r_j².

    r: (R,) relative magnitudes |P_i/P_0|; d2 > 1: allowed spread squared. Returns na, cc, u, v,
    each (R, R) with rows i, columns j."""
    ri, rj = r[:, None], r[None, :]
    return (ri * ri) * (rj * rj) * (d2 - 1.0), ri * ri - d2 * (rj * rj), 2.0 * ri * ri * rj, 2.0 * d2 * ri * rj * rj


def _pair_hull(half_inv_na, minus_2cc, four_na_cc, u, v, cp):
    """The union of the forbidden open intervals (in x) of every ordered pair at one phase
    (cp: (R,) cos(φ + θ_i)), as (lo, band start, band end): lo the end of the union's component
    that starts at x = 0 (0: none) and the band the hull of the other intervals ((inf, 0): none).
    The phase-independent
    (R, R) inputs are 1/(2na), −2cc, 4na·cc, u, v of :func:`tracking_pair_coeffs`."""
    b = u * cp[None, :] - v * cp[:, None]
    disc = b * b + four_na_cc
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    pos = b >= 0
    s = b + jnp.where(pos, sq, -sq)                 # |s| = |b| + sq: no cancellation
    s = jnp.where(s == 0, 1.0, s)
    big, other = s * half_inv_na, minus_2cc / s     # the roots: big·other = −cc/na
    r1, r2 = jnp.where(pos, other, big), jnp.where(pos, big, other)
    has = (disc > 0) & (r2 > 0)
    # the connected component of the union that contains x = 0 (a lower bound), exactly: grow its
    # end over the intervals that start inside it until none does
    grow = lambda lo: jnp.max(jnp.where(has & (r1 <= lo), r2, lo))
    lo = jax.lax.while_loop(lambda lo2: lo2[1] > lo2[0], lambda lo2: (lo2[1], grow(lo2[1])),
                            (0.0, grow(0.0)))[1]
    rest = has & (r1 > lo)
    return lo, jnp.min(jnp.where(rest, r1, jnp.inf)), jnp.max(jnp.where(rest, r2, 0.0))


def _tracking_edges_db(low, start, end, feasible, applies):
    """(K, P) union summary in x (lower-component end, band start, band end) to dB bounds."""
    band = end > 0
    lo = jnp.where(low > 0, _db(jnp.where(low > 0, low, 1.0) * (1.0 + EDGE_REL)), -BIG_DB)
    blo = jnp.where(band, _db(jnp.where(band, start, 1.0) * (1.0 - EDGE_REL)), -BIG_DB)
    bhi = jnp.where(band, _db(jnp.where(band, end, 1.0) * (1.0 + EDGE_REL)), -BIG_DB)
    fe = feasible[:, None]
    lo, hi = jnp.where(fe, lo, BIG_DB), jnp.where(fe, BIG_DB + 0.0 * lo, -BIG_DB)
    blo, bhi = jnp.where(fe, blo, -BIG_DB), jnp.where(fe, bhi, -BIG_DB)
    ap = applies[:, None]
    return (jnp.where(ap, lo, -BIG_DB), jnp.where(ap, hi, BIG_DB),
            jnp.where(ap, blo, -BIG_DB), jnp.where(ap, bhi, -BIG_DB))


@jax.jit
def tracking_bounds_dense(rel_mag_db, theta, delta_db, applies, phases_rad):
    """Reference implementation of :func:`tracking_bounds` over every ordered pair of the given
    points (R² pairs per phase, no reduction); kept to test the exact pair reduction against."""
    K, R = rel_mag_db.shape
    P = phases_rad.shape[0]
    r = jnp.power(10.0, rel_mag_db / 20.0)                                           # (K, R)
    c = (jnp.cos(phases_rad)[None, :, None] * jnp.cos(theta)[:, None, :]
         - jnp.sin(phases_rad)[None, :, None] * jnp.sin(theta)[:, None, :])          # (K, P, R)
    d2 = jnp.power(10.0, delta_db / 10.0)                                             # (K,)
    feasible = d2 > 1.0
    na, cc, u, v = jax.vmap(tracking_pair_coeffs)(r, jnp.where(feasible, d2, 2.0))    # (K, R, R)
    kk = jnp.repeat(jnp.arange(K), P)
    pre = (0.5 / na, -2.0 * cc, 4.0 * na * cc, u, v)
    low, start, end = (o.reshape(K, P) for o in jax.lax.map(
        lambda a: _pair_hull(*(x[a[0]] for x in pre), a[1]), (kk, c.reshape(K * P, R))))
    return _tracking_edges_db(low, start, end, feasible, applies)


HULL_TOL = 1e-10  # relative margin (of the squared template size) for "strictly inside the hull"


def _hull_candidates(w) -> np.ndarray:
    """Indices of the points ``w`` (m,) complex that may be the farthest point of the set from
    some point of the plane: the convex hull's vertices, and every point not proven strictly
    inside the hull polygon. A point p is dropped only when it lies to the left of every edge of
    the (counterclockwise) polygon through the hull vertices V by more than
    ``HULL_TOL``·size² (the rounding error of the cross products is ~1e-16·size²): then the
    polygon winds around p, so p ∈ conv(V) — whatever the accuracy of the hull routine — and
    |p − q| <= max_{v∈V} |v − q| for every q (|· − q|² is convex). Degenerate sets (fewer than
    4 points, collinear, hull failure) keep every point."""
    m = w.size
    if m < 4:
        return np.arange(m)
    try:
        from scipy.spatial import ConvexHull
        vert = ConvexHull(np.stack([w.real, w.imag], 1)).vertices
    except Exception:  # noqa: BLE001 - qhull precision / degenerate input: keep everything
        return np.arange(m)
    if vert.size < 3:
        return np.arange(m)
    V = w[vert]
    e = np.roll(V, -1) - V                                                            # edges
    cross = (np.conj(e)[:, None] * (w[None, :] - V[:, None])).imag                    # (nv, m)
    size2 = np.max(np.abs(w - w.mean())) ** 2
    inside = np.all(cross > HULL_TOL * size2, axis=0)
    keep = ~inside
    keep[vert] = True
    return np.flatnonzero(keep)


def tracking_pairs(r, theta, d2, multiple: int = 8):
    """Host-side pair set of the exact reduced tracking computation (see :func:`tracking_bounds`).

    r, theta: (K, R) relative magnitudes and phases of the (outline) points; d2 (K,) > 1.
    Returns ai, bi (K, Ri) = d2·cos θ_i/r_i, d2·sin θ_i/r_i of the distinct points (the
    "max |T|" side), aj, bj (K, Hj) = cos θ_j/r_j, sin θ_j/r_j of the hull candidates of the
    inverted template 1/(P_j/P_0) (the "min |T|" side) and E (K, Ri, Hj) = (d2 − 1)(1/r_j² −
    d2/r_i²). Rows are padded to a common width by repeating their own points (exact)."""
    K = r.shape[0]
    z = r * np.exp(1j * theta)
    I_rows: list[np.ndarray] = []   # per row k: the index sets I, J (as in the docstring)
    J_rows: list[np.ndarray] = []
    for k in range(K):
        u = np.unique(z[k], return_index=True)[1]
        I_rows.append(u)
        J_rows.append(u[_hull_candidates(1.0 / z[k, u])])
    Ri = -(-max(len(x) for x in I_rows) // multiple) * multiple
    Hj = -(-max(len(x) for x in J_rows) // multiple) * multiple
    I = np.stack([np.resize(x, Ri) for x in I_rows])  # noqa: E741 (I, J: index sets, as in the docstring)
    J = np.stack([np.resize(x, Hj) for x in J_rows])
    take = lambda a, ix: np.take_along_axis(a, ix, 1)
    d = d2[:, None]
    ri, ti, rj, tj = take(r, I), take(theta, I), take(r, J), take(theta, J)
    E = (d2 - 1.0)[:, None, None] * (1.0 / (rj * rj)[:, None, :] - (d / (ri * ri))[:, :, None])
    return d * np.cos(ti) / ri, d * np.sin(ti) / ri, np.cos(tj) / rj, np.sin(tj) / rj, E


_TRACK_CHUNK = 16  # phases per step of the tracking kernel (working set ~ 2 · 16 · Ri · Hj doubles)


def _track_rest(r1, r2, lo):
    """Start and end of the hull of the pair intervals (C, M) that start above the current
    lower-component ends lo (C,); the end is +inf where some interval straddles lo
    (r1 <= lo < r2), i.e. where the lower component still grows."""
    above = r1 > lo[:, None]
    st = jnp.min(jnp.where(above, r1, jnp.inf), 1)
    en = jnp.max(jnp.where(above, r2, jnp.where(r2 > lo[:, None], jnp.inf, 0.0)), 1)
    return st, en


@jax.jit
def _tracking_kernel(ai, bi, aj, bj, E, inv_d1, feasible, applies, cph, sph):
    """Union of the pair intervals at every (frequency, phase), in dB (see :func:`tracking_bounds`).

    With g_i = cos(φ + θ_i)/r_i, h_i = 1/r_i², |T_i|^-2 = 1 + 2 g_i/x + h_i/x², so pair (i, j)
    forbids |T_i|² > d2·|T_j|² ⇔ (d2 − 1)x² − 2B·x − A < 0, B = g_j − d2·g_i, A = h_j − d2·h_i:
    the open interval between the roots (B ± √(B² + E))/(d2 − 1), E = (d2 − 1)·A, where
    B² + E > 0 and the upper root is > 0 — the quadratic of :func:`tracking_pair_coeffs` divided
    by r_i² r_j². The roots are formed without cancellation (the larger-magnitude one as
    B ± √·, the other as −E over it) in units of (d2 − 1)·x and scaled at the end."""
    K = ai.shape[0]
    P = cph.shape[0]
    C = _TRACK_CHUNK
    nc = -(-P // C)
    pad = lambda x: jnp.concatenate([x, jnp.broadcast_to(x[-1:], (nc * C - P,))]).reshape(nc, C)
    cpc, spc = pad(cph), pad(sph)

    def item(a):
        k, ch = a
        cp, sp = cpc[ch][:, None], spc[ch][:, None]
        gi = cp * ai[k][None] - sp * bi[k][None]                                     # (C, Ri)
        gj = cp * aj[k][None] - sp * bj[k][None]                                     # (C, Hj)
        B = gj[:, None, :] - gi[:, :, None]                                          # (C, Ri, Hj)
        Ek = E[k][None]
        D = B * B + Ek
        sq = jnp.sqrt(jnp.maximum(D, 0.0))
        pos = B >= 0
        t = B + jnp.where(pos, sq, -sq)
        t = jnp.where(t == 0, 1.0, t)
        o = -Ek / t
        s1, s2 = jnp.where(pos, o, t), jnp.where(pos, t, o)
        has = (D > 0) & (s2 > 0)
        r1 = jnp.where(has, s1, jnp.inf).reshape(C, -1)
        r2 = jnp.where(has, s2, 0.0).reshape(C, -1)
        r1, r2 = jax.lax.optimization_barrier((r1, r2))
        # the component of the union containing x = 0: grow its end over the intervals that
        # start inside it until none does (as in :func:`_pair_hull`), all C phases at once
        lo = jnp.max(jnp.where(r1 <= 0.0, r2, 0.0), 1)
        st, en = _track_rest(r1, r2, lo)

        def body(s):
            lo = s[0]
            g = jnp.max(jnp.where(r1 <= lo[:, None], r2, lo[:, None]), 1)
            return (g,) + _track_rest(r1, r2, g) + (jnp.any(g > lo),)
        lo, st, en, _ = jax.lax.while_loop(lambda s: s[3] & jnp.any(s[2] == jnp.inf), body,
                                           (lo, st, en, jnp.array(True)))
        return lo, st, en

    kk = jnp.repeat(jnp.arange(K), nc)
    cc = jnp.tile(jnp.arange(nc), K)
    low, start, end = (o.reshape(K, nc * C)[:, :P] * inv_d1[:, None] for o in jax.lax.map(item, (kk, cc)))
    return _tracking_edges_db(low, start, end, feasible, applies)


def _tracking(r, theta, delta_db, applies, phases_rad):
    d2 = np.power(10.0, np.asarray(delta_db, float) / 10.0)
    feasible = d2 > 1.0
    d2 = np.where(feasible, d2, 2.0)
    pre = tracking_pairs(np.asarray(r, float), np.asarray(theta, float), d2)
    return _tracking_kernel(*(jnp.asarray(x) for x in pre), jnp.asarray(1.0 / (d2 - 1.0)), jnp.asarray(feasible),
                            jnp.asarray(applies), jnp.asarray(np.cos(phases_rad)), jnp.asarray(np.sin(phases_rad)))


def tracking_bounds(rel_mag_db, theta, delta_db, applies, phases_rad):
    """Tracking bounds (K, P) in dB from template points (K, R) (relative magnitude dB, phase rad),
    allowed spread |TU|/|TL| (K,) dB and the phase grid (P,) rad.

    Exact pair formulation: each ordered pair (i, j) of template points forbids the open interval
    of x = |L0| between the roots of its quadratic (:func:`tracking_pair_coeffs`), and the spread
    spec max_i|T_i| <= (|TU|/|TL|)·min_j|T_j| holds exactly where no pair forbids x. The union of
    the pair intervals is stored as a lower bound (the end of its component reaching x = 0, exact)
    and one band, the hull of the other intervals (conservative only where the union has several
    components above the lower bound); no upper bound (every |T_i| → 1 as x → ∞).
    Edges are widened by ``EDGE_REL`` (relative) so rounding never puts a forbidden x in the
    allowed set. Where TU <= TL (spread <= 0 dB) no magnitude is allowed.

    Exact pair reduction (same union, fewer pairs). With w_j = 1/(P_j/P_0) and q = −x·e^{jφ},
    |1 + 1/L_j| = |w_j − q|/x, so min_j |T_j| is attained where |w_j − q| is largest. |· − q|² is
    convex, so that maximum over the points is attained at a vertex of their convex hull
    (:func:`_hull_candidates` keeps those and every point not proven strictly inside). If pair
    (i, j) forbids x, so does (i, j*) with j* a kept point farthest from q (|T_j*| <= |T_j|), so
    restricting j to the kept points leaves the union — hence every bound — unchanged; likewise
    for dropping repeated points. The i side ("max |T|", a nearest-point problem) keeps every
    distinct point. Runs as a loop over (frequency, 16-phase chunk) with the Ri·Hj pairs
    vectorised; see :func:`tracking_bounds_dense` for the unreduced R² computation."""
    return _tracking(np.power(10.0, np.asarray(rel_mag_db, float) / 20.0), theta, delta_db, applies,
                     np.asarray(phases_rad, float))


# ------------------------------------------------------------------- driver
def compute_bounds(template: Template, specs: list[Spec], phases_deg=None, max_tracking_points: int = 128,
                   max_points: int = 512) -> Bounds:
    """Bounds of every spec at every template frequency on the nominal-phase grid (deg).

    Templates larger than ``max_points`` (per-point specs) or ``max_tracking_points`` (tracking)
    are first reduced to their Nichols outline (:func:`reduce_template`); pass ``max_points=None``
    for the exact every-point computation. All per-point specs run in one fused kernel."""
    require_x64("compute_bounds")
    if not specs:
        raise QFTInputError("specs", [], "give at least one specification")
    phases = phase_grid() if phases_deg is None else np.asarray(phases_deg, float)
    if phases.ndim != 1 or phases.size < 2 or not np.all(np.diff(phases) > 0):
        raise QFTInputError("phases_deg", phases.tolist()[:5], "an increasing grid of at least 2 phases")
    w = template.omegas
    rel = template.relative
    rho, theta = np.abs(rel), np.angle(rel)
    logmag = np.log(rho)
    pim = np.abs(template.points)
    ph_rad = np.radians(phases)
    point_keep = _outline(theta, logmag, rel.shape[1] if max_points is None else max_points)
    parts: list[list[np.ndarray] | None] = [None] * len(specs)
    pp = [s for s, spec in enumerate(specs) if spec.kind != "tracking"]
    if pp:
        out = _point_specs([specs[s].kind for s in pp], np.stack([specs[s].weight_at(w) for s in pp]),
                           np.stack([specs[s].applies(w) for s in pp]), rho, theta, pim, point_keep, ph_rad)
        out = [np.asarray(o) for o in out]
        for n, s in enumerate(pp):
            parts[s] = [o[n] for o in out]
    track_keep = None
    for s, spec in enumerate(specs):
        if spec.kind != "tracking":
            continue
        if track_keep is None:
            track_keep = _outline(theta, logmag, max_tracking_points)
        delta = 20.0 * np.log10(spec.weight_at(w))
        out = _tracking(np.take_along_axis(rho, track_keep, 1), np.take_along_axis(theta, track_keep, 1), delta,
                        np.asarray(spec.applies(w)), ph_rad)
        parts[s] = [np.asarray(o) for o in out]
    filled = cast("list[list[np.ndarray]]", parts)  # every spec is per-point or tracking: all set above
    lo, hi, blo, bhi = (np.stack([p[i] for p in filled]) for i in range(4))
    lo, hi, blo, bhi = normalise_bands(lo, hi, blo, bhi)
    return Bounds(np.asarray(w), phases, tuple(s.name for s in specs), lo, hi, blo, bhi,
                  meta={"n_template_points": int(rel.shape[1]),
                        "n_points_used": {"per_point_specs": int(point_keep.shape[1]),
                                          "tracking": int(min(rel.shape[1], max_tracking_points))}})


def normalise_bands(lo, hi, blo, bhi):
    """Fold bands that reach the ends of the magnitude axis (or of the allowed interval) into the
    lower/upper bound, so a band only remains where the bound is genuinely two-piece."""
    has = bhi > blo
    low_end = has & (blo <= lo)
    lo = np.where(low_end, np.maximum(lo, bhi), lo)
    high_end = has & (bhi >= hi)
    hi = np.where(high_end & ~low_end, np.minimum(hi, blo), hi)
    gone = low_end | high_end
    blo = np.where(gone, -BIG_DB, blo)
    bhi = np.where(gone, -BIG_DB, bhi)
    return lo, hi, blo, bhi


# ------------------------------------------------------------------- distance for tuners
def _interp_phase(arr, phases_deg, phi_deg):
    """Linear interpolation along the last (phase) axis, periodic with 360 deg."""
    p0, p1 = phases_deg[0], phases_deg[-1]
    span = p1 - p0
    phi = jnp.where(span >= 360.0 - 1e-9, p0 + jnp.mod(phi_deg - p0, 360.0), phi_deg)  # jit-safe
    step = (p1 - p0) / (phases_deg.shape[0] - 1)
    x = jnp.clip((phi - p0) / step, 0.0, phases_deg.shape[0] - 1.000001)
    i = jnp.floor(x).astype(int)
    t = x - i
    take = lambda a, j: jnp.take_along_axis(a, j[..., None], axis=-1)[..., 0]
    return take(arr, i) * (1 - t) + take(arr, i + 1) * t


def loop_margins_db(bounds_arrays, phases_deg, L0, tau_db: float | None = None):
    """Signed distance (dB) of each nominal loop value L0[k] from the allowed region at ω_k,
    per spec: positive inside, negative outside. ``bounds_arrays`` = (lo, hi, band_lo, band_hi),
    each (S, K, P). With ``tau_db`` the min/max are smoothed (log-sum-exp at temperature tau)."""
    lo, hi, blo, bhi = bounds_arrays
    phases_deg = jnp.asarray(phases_deg)
    m = 20.0 * jnp.log10(jnp.abs(L0))
    phi = jnp.degrees(jnp.angle(L0))
    vals = [_interp_phase(jnp.asarray(a), phases_deg, phi[None, :]) for a in (lo, hi, blo, bhi)]
    LO, HI, BLO, BHI = vals
    terms_band = jnp.stack([BLO - m, m - BHI])
    if tau_db is None:
        band = jnp.max(terms_band, 0)
        return jnp.min(jnp.stack([m - LO, HI - m, band]), 0)
    band = tau_db * jax.nn.logsumexp(terms_band / tau_db, axis=0)
    return -tau_db * jax.nn.logsumexp(-jnp.stack([m - LO, HI - m, band]) / tau_db, axis=0)


def signed_distance_db(bounds: Bounds, L0, tau_db: float | None = 0.25):
    """Smooth signed distance (dB) of nominal loop values L0 (K,) from the composite allowed
    region at each design frequency (positive inside). Differentiable in L0."""
    arrs = tuple(jnp.asarray(a) for a in (bounds.lo_db, bounds.hi_db, bounds.band_lo_db, bounds.band_hi_db))
    per_spec = loop_margins_db(arrs, bounds.phases_deg, jnp.asarray(L0), tau_db)
    if tau_db is None:
        return jnp.min(per_spec, 0)
    return -tau_db * jax.nn.logsumexp(-per_spec / tau_db, axis=0)
