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
templates of connected parameter boxes). Tracking bounds the spread max_i|T_i| / min_i|T_i| by
|TU|/|TL|; it is found by a scan over |L0| in ``tracking_step_db`` steps (0.5 dB; features of the
bound narrower than a step can be missed) over a range where the answer can change, refined by
bisection, on the
template reduced to its Nichols outline (column and row extremes) when it has more than
``max_tracking_points`` points.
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


def _violation(r, c, d2, mag):
    """max_i |T_i|^2 - d2 * min_i |T_i|^2 for |L0| = mag (linear), template points r (linear
    relative magnitude) with c = cos(phase + θ_i); > 0 where the spread exceeds sqrt(d2)."""
    x = mag[..., None] * r
    t2 = x * x / jnp.maximum(1.0 + 2.0 * x * c + x * x, 1e-300)
    return jnp.max(t2, -1) - d2 * jnp.min(t2, -1)


def tracking_grid(rel_mag_db, delta_db, step_db: float):
    """Per-frequency scan grids (K, G): from where the spread surely exceeds the allowed one (or
    120 dB below the top when small loops are allowed) up to where it surely falls below it."""
    d = 10.0 ** (np.maximum(delta_db, 1e-9) / 20.0)
    top = 20 * np.log10((d + 1) / (d - 1)) - rel_mag_db.min(1) + 1.0
    spread_r = rel_mag_db.max(1) - rel_mag_db.min(1)
    g = 10.0 ** ((spread_r - delta_db) / 40.0)
    x_lo = np.where(spread_r > delta_db, (g - 1) / (g + 1), np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        bottom = np.where(np.isfinite(x_lo) & (x_lo > 0), 20 * np.log10(x_lo) - rel_mag_db.max(1) - 1.0, top - 120.0)
    bottom = np.maximum(bottom, top - 200.0)
    n = int(np.ceil(np.max(top - bottom) / step_db)) + 2
    return bottom[:, None] + step_db * np.arange(n)[None, :]


@partial(jax.jit, static_argnames=("n_bisect",))
def tracking_bounds(rel_mag_db, theta, delta_db, applies, phases_rad, grid_db, n_bisect: int = 22):
    """Tracking bounds (K, P) from reduced template points (K, R), allowed spread (K,) dB and
    per-frequency scan grids (K, G) dB."""
    G = grid_db.shape[1]
    r = jnp.power(10.0, rel_mag_db / 20.0)[:, None, :]               # (K, 1, R)
    c = (jnp.cos(phases_rad)[None, :, None] * jnp.cos(theta)[:, None, :]
         - jnp.sin(phases_rad)[None, :, None] * jnp.sin(theta)[:, None, :])          # (K, P, R)
    d2 = jnp.power(10.0, delta_db / 10.0)[:, None]                    # (K, 1)
    M = jnp.power(10.0, grid_db / 20.0)                               # (K, G)
    # the scan only classifies grid points, so it runs in float32 (twice the SIMD width); the
    # bisection below refines every edge in float64
    f32 = jnp.float32
    viol = _violation(r[:, :, None, :].astype(f32), c[:, :, None, :].astype(f32), d2[:, :, None].astype(f32),
                      M[:, None, :].astype(f32))  # (K, P, G)
    ok = viol <= 0
    any_ok = jnp.any(ok, -1)
    first = jnp.argmax(ok, -1)
    last = G - 1 - jnp.argmax(ok[..., ::-1], -1)
    idx = jnp.arange(G)
    inside = (idx >= first[..., None]) & (idx <= last[..., None])
    bad_inside = inside & ~ok
    has_band = jnp.any(bad_inside, -1)
    band_first = jnp.argmax(bad_inside, -1)
    band_last = G - 1 - jnp.argmax(bad_inside[..., ::-1], -1)

    def f(m_db):  # > 0 means violating; m_db (K, P)
        return _violation(r, c, d2, jnp.power(10.0, m_db / 20.0))

    def bisect(a, b, a_bad):
        def body(_, ab):
            lo_, hi_ = ab
            mid = 0.5 * (lo_ + hi_)
            move_lo = (f(mid) > 0) == a_bad
            return jnp.where(move_lo, mid, lo_), jnp.where(move_lo, hi_, mid)
        lo_, hi_ = jax.lax.fori_loop(0, n_bisect, body, (a, b))
        return jnp.where(a_bad, hi_, lo_)  # the allowed side

    g = lambda i: jnp.take_along_axis(grid_db, jnp.clip(i, 0, G - 1), axis=1)
    t_, f_ = jnp.ones_like(any_ok), jnp.zeros_like(any_ok)
    lo = jnp.where(first > 0, bisect(g(first - 1), g(first), t_), -BIG_DB)
    hi = jnp.where(last < G - 1, bisect(g(last), g(last + 1), f_), BIG_DB)
    blo = bisect(g(band_first - 1), g(band_first), f_)
    bhi = bisect(g(band_last), g(band_last + 1), t_)
    lo = jnp.where(any_ok, lo, BIG_DB)
    hi = jnp.where(any_ok, hi, -BIG_DB)
    blo = jnp.where(has_band & any_ok, blo, -BIG_DB)
    bhi = jnp.where(has_band & any_ok, bhi, -BIG_DB)
    ap = applies[:, None]
    return (jnp.where(ap, lo, -BIG_DB), jnp.where(ap, hi, BIG_DB),
            jnp.where(ap, blo, -BIG_DB), jnp.where(ap, bhi, -BIG_DB))


# ------------------------------------------------------------------- driver
def compute_bounds(template: Template, specs: list[Spec], phases_deg=None,
                   tracking_step_db: float = 0.5, max_tracking_points: int = 128,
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
            grid = tracking_grid(rm, delta, tracking_step_db)
            out = tracking_bounds(jnp.asarray(rm), jnp.asarray(th), jnp.asarray(delta), applies, ph_rad,
                                  jnp.asarray(grid))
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
