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
template reduced to its Nichols outline when it has more than ``max_tracking_points`` points
(O(R²) pairs per phase).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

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


@partial(jax.jit, static_argnames=("kind",))
def point_spec_bounds(kind: str, rho, theta, pim, W, applies, phases_rad):
    """Bounds of one per-point spec. rho, theta, pim: (K, N); W, applies: (K,); phases: (P,).

    Returns lo, hi, band_lo, band_hi in dB, each (K, P). The per-point limits are reduced in
    linear nominal-loop magnitude (x/ρ_i); logarithms are taken of the (K, P) results only.
    """
    # cos(φ + θ_i) by the sum formula: no transcendental per (phase, point)
    cos_psi = (jnp.cos(phases_rad)[None, :, None] * jnp.cos(theta)[:, None, :]
               - jnp.sin(phases_rad)[None, :, None] * jnp.sin(theta)[:, None, :])   # (K, P, N)
    Wk = W[:, None, None]
    a, b, c = _point_coeffs(kind, Wk, cos_psi, pim[:, None, :])
    lo, hi, blo, bhi, empty = _quadratic_allowed(a, b, c)
    inv_r = (1.0 / rho)[:, None, :]
    LO = jnp.max(jnp.where(empty, jnp.inf, lo * inv_r), -1)
    HI = jnp.min(jnp.where(empty, 0.0, hi * inv_r), -1)
    has = bhi > 0
    BLO = jnp.min(jnp.where(has, blo * inv_r, jnp.inf), -1)
    BHI = jnp.max(jnp.where(has, bhi * inv_r, 0.0), -1)

    def db(x, at_zero, at_inf):
        ok = (x > 0) & jnp.isfinite(x)
        return jnp.where(ok, _db(jnp.where(ok, x, 1.0)), jnp.where(x <= 0, at_zero, at_inf))
    LO, HI = db(LO, -BIG_DB, BIG_DB), db(HI, -BIG_DB, BIG_DB)
    no_band = ~(BLO < BHI)
    BLO = jnp.where(no_band, -BIG_DB, db(BLO, -BIG_DB, BIG_DB))
    BHI = jnp.where(no_band, -BIG_DB, db(BHI, -BIG_DB, BIG_DB))
    ap = applies[:, None]
    return (jnp.where(ap, LO, -BIG_DB), jnp.where(ap, HI, BIG_DB),
            jnp.where(ap, BLO, -BIG_DB), jnp.where(ap, BHI, -BIG_DB))


# ------------------------------------------------------------------- tracking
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


def reduce_template(rel: np.ndarray, max_points: int) -> np.ndarray:
    """Indices of the template points kept for the tracking scan: the outline of each frequency's
    template in the Nichols plane, as the extreme-magnitude points of max_points/4 phase columns
    and the extreme-phase points of max_points/4 magnitude rows. |T| = |L/(1+L)| is analytic in L,
    so its extremes over a connected template lie on the outline (maximum modulus principle)."""
    K, N = rel.shape
    if N <= max_points:
        return np.tile(np.arange(N), (K, 1))
    nb = max(max_points // 4, 1)
    ph, mg = np.angle(rel), np.log(np.abs(rel))
    return np.stack([np.concatenate([_extremes(ph[k], mg[k], nb), _extremes(mg[k], ph[k], nb)]) for k in range(K)])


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


@jax.jit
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
    allowed set. Where TU <= TL (spread <= 0 dB) no magnitude is allowed. Runs as a loop over
    (frequency, phase) with the R² pairs vectorised (R² doubles of working set)."""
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


# ------------------------------------------------------------------- driver
def compute_bounds(template: Template, specs: list[Spec], phases_deg=None, max_tracking_points: int = 128,
                   max_points: int = 512) -> Bounds:
    """Bounds of every spec at every template frequency on the nominal-phase grid (deg).

    Templates larger than ``max_points`` (per-point specs) or ``max_tracking_points`` (tracking)
    are first reduced to their Nichols outline (:func:`reduce_template`); pass ``max_points=None``
    for the exact every-point computation."""
    require_x64("compute_bounds")
    if not specs:
        raise QFTInputError("specs", [], "give at least one specification")
    phases = phase_grid() if phases_deg is None else np.asarray(phases_deg, float)
    if phases.ndim != 1 or phases.size < 2 or not np.all(np.diff(phases) > 0):
        raise QFTInputError("phases_deg", phases.tolist()[:5], "an increasing grid of at least 2 phases")
    w = template.omegas
    rel = template.relative
    rho, theta = np.abs(rel), np.angle(rel)
    pim = np.abs(template.points)
    ph_rad = jnp.asarray(np.radians(phases))
    point_keep = reduce_template(rel, rel.shape[1] if max_points is None else max_points)
    parts = []
    for spec in specs:
        applies = jnp.asarray(spec.applies(w))
        if spec.kind == "tracking":
            delta = 20.0 * np.log10(spec.weight_at(w))
            keep = reduce_template(rel, max_tracking_points)
            rm = np.take_along_axis(_np_db(rho), keep, 1)
            th = np.take_along_axis(theta, keep, 1)
            out = tracking_bounds(jnp.asarray(rm), jnp.asarray(th), jnp.asarray(delta), applies, ph_rad)
        else:
            W = jnp.asarray(spec.weight_at(w))
            keep = point_keep
            out = point_spec_bounds(spec.kind, jnp.asarray(np.take_along_axis(rho, keep, 1)),
                                    jnp.asarray(np.take_along_axis(theta, keep, 1)),
                                    jnp.asarray(np.take_along_axis(pim, keep, 1)), W, applies, ph_rad)
        parts.append([np.asarray(o) for o in out])
    lo, hi, blo, bhi = (np.stack([p[i] for p in parts]) for i in range(4))
    lo, hi, blo, bhi = _normalise(lo, hi, blo, bhi)
    return Bounds(np.asarray(w), phases, tuple(s.name for s in specs), lo, hi, blo, bhi,
                  meta={"n_template_points": int(rel.shape[1]),
                        "n_points_used": {"per_point_specs": int(point_keep.shape[1]),
                                          "tracking": int(min(rel.shape[1], max_tracking_points))}})


def _normalise(lo, hi, blo, bhi):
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


def _np_db(x):
    return 20.0 * np.log10(x)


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
