"""QFT bounds against brute force over a fine magnitude grid and every template point."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qftjax.bounds import BIG_DB, compute_bounds, phase_grid, signed_distance_db
from qftjax.errors import QFTInputError
from qftjax.linear.tf import tf
from qftjax.specs import Spec, Weight
from qftjax.templates import template_from_points

TU = tf([25 / 6, 25.0], [1.0, 8.0, 25.0])
TL = tf([100.0], [1.0, 17.0, 80.0, 100.0])
OMEGAS = np.array([0.7, 2.0, 6.0])
EPS_DB = 0.02


def random_template(seed, n=30):
    rng = np.random.default_rng(seed)
    base = np.exp(rng.normal(0, 1.0, (3, 1)) + 1j * rng.uniform(-np.pi, 0, (3, 1)))
    pts = base * np.exp(rng.uniform(-0.4, 0.4, (3, n)) + 1j * rng.uniform(-0.5, 0.5, (3, n)))
    pts[:, 0] = base[:, 0]
    return template_from_points(OMEGAS, pts)


def random_specs(seed):
    rng = np.random.default_rng(100 + seed)
    return [Spec("stability", Weight(float(rng.uniform(1.05, 2.0)))),
            Spec("output_disturbance", Weight(tf([float(rng.uniform(0.5, 2.0)), 0.0], [1.0, float(rng.uniform(1, 10))]))),
            Spec("input_disturbance", Weight(float(rng.uniform(0.2, 1.0)))),
            Spec("control_effort", Weight(float(rng.uniform(0.5, 5.0)))),
            Spec("tracking", upper=TU, lower=TL)]


def meets(spec, T, k, L0):
    """Brute force: does the spec hold for every template point, for each nominal loop value?"""
    L = L0[:, None] * T.relative[k][None, :]
    if spec.kind == "tracking":
        t = 20 * np.log10(np.abs(L / (1 + L)))
        return (t.max(1) - t.min(1)) <= 20 * np.log10(spec.weight_at(T.omegas[k:k + 1])[0])
    W = spec.weight_at(T.omegas[k:k + 1])[0]
    S = 1 / (1 + L)
    val = {"stability": np.abs(L * S), "output_disturbance": np.abs(S),
           "input_disturbance": np.abs(T.points[k][None] * S),
           "control_effort": np.abs(L0[:, None] / T.nominal[k] * S)}[spec.kind]
    return np.all(val <= W, axis=1)


@pytest.mark.parametrize("seed", range(4))
def test_inside_meets_and_just_outside_violates(seed):
    T, specs = random_template(seed), random_specs(seed)
    phases = phase_grid(15.0)
    B = compute_bounds(T, specs, phases)
    mags = np.linspace(-50, 50, 2001)
    for s, spec in enumerate(specs):
        for k in range(len(OMEGAS)):
            for p, phi in enumerate(phases):
                ours = B.allowed(k, np.full(mags.shape, phi), mags, spec=s)
                L0 = 10 ** (mags / 20) * np.exp(1j * np.radians(phi))
                inside = ours & _away_from_edges(B, s, k, p, mags)
                assert np.all(meets(spec, T, k, L0[inside])), (spec.kind, k, phi)
                edges = [B.lo_db[s, k, p], B.hi_db[s, k, p], B.band_lo_db[s, k, p], B.band_hi_db[s, k, p]]
                for e in edges:
                    if abs(e) >= BIG_DB or not (-49 < e < 49):
                        continue
                    probe = np.array([e - EPS_DB, e + EPS_DB])
                    out = ~B.allowed(k, np.full(2, phi), probe, spec=s)
                    if not np.any(out):
                        continue  # an edge of an empty band
                    L0p = 10 ** (probe[out] / 20) * np.exp(1j * np.radians(phi))
                    assert not np.any(meets(spec, T, k, L0p)), (spec.kind, k, phi, e)


def _away_from_edges(B, s, k, p, mags):
    edges = np.array([B.lo_db[s, k, p], B.hi_db[s, k, p], B.band_lo_db[s, k, p], B.band_hi_db[s, k, p]])
    return np.min(np.abs(mags[:, None] - edges[None]), axis=1) > 1e-6


def box_template(seed, n, base, mag_spread, phase_spread):
    """A filled Nichols rectangle of n points around ``base`` at every frequency (nominal first)."""
    rng = np.random.default_rng(seed)
    pts = np.stack([base * np.exp(rng.uniform(-mag_spread, mag_spread, n) + 1j * rng.uniform(-phase_spread, phase_spread, n))
                    for _ in OMEGAS])
    pts[:, 0] = base
    return template_from_points(OMEGAS, pts)


def test_tracking_on_reduced_large_template_matches_brute_force():
    T = box_template(7, 3000, np.exp(0.3 - 1j * 2.0), 0.6, 0.4)
    spec = Spec("tracking", upper=TU, lower=TL)
    phases = phase_grid(30.0)
    B = compute_bounds(T, [spec], phases, max_tracking_points=256)
    for k in range(3):
        for p, phi in enumerate(phases):
            lo = B.lo_db[0, k, p]
            if abs(lo) >= BIG_DB:
                continue
            L0 = 10 ** (np.array([lo - 0.3, lo + 0.3]) / 20) * np.exp(1j * np.radians(phi))
            ok = meets(spec, T, k, L0)
            assert not ok[0] and ok[1], (k, phi, lo)


def test_infeasible_frequency_is_reported():
    T = random_template(0)
    tight = Spec("output_disturbance", Weight(1e-3), freq_range_rad_s=(5.0, 10.0))
    effort = Spec("control_effort", Weight(1e-3), freq_range_rad_s=(5.0, 10.0))
    B = compute_bounds(T, [tight, effort], phase_grid(10.0))
    inf = B.infeasible()
    assert [i["omega_rad_s"] for i in inf] == [6.0] and inf[0]["all_phases_empty"]


def test_signed_distance_sign_and_gradient():
    T, specs = random_template(1), random_specs(1)
    B = compute_bounds(T, specs, phase_grid(1.0))
    rng = np.random.default_rng(0)
    L0 = 10 ** (rng.uniform(-20, 40, 3) / 20) * np.exp(1j * np.radians(rng.uniform(-350, -10, 3)))
    exact = np.asarray(signed_distance_db(B, L0, tau_db=None))
    for k in range(3):
        ph = np.degrees(np.angle(L0[k])) % 360 - 360
        p = np.argmin(np.abs(B.phases_deg - ph))
        Lg = 10 ** (20 * np.log10(abs(L0[k])) / 20) * np.exp(1j * np.radians(B.phases_deg[p]))
        grid_inside = bool(np.all([meets(s, T, k, np.array([Lg]))[0] for s in specs]))
        d = float(signed_distance_db(B, np.array([Lg, Lg, Lg]), tau_db=None)[k])
        if abs(d) > 0.05:
            assert (d > 0) == grid_inside
    assert exact.shape == (3,)

    def f(x):  # x = (log-magnitude dB, phase deg) of the nominal loop at each frequency
        L = 10 ** (x[:3] / 20) * jnp.exp(1j * jnp.radians(x[3:]))
        return jnp.sum(signed_distance_db(B, L, tau_db=0.5))
    x0 = jnp.concatenate([jnp.asarray(20 * np.log10(np.abs(L0))), jnp.asarray(np.degrees(np.angle(L0)))])
    g = np.asarray(jax.grad(f)(x0))
    h = 1e-5
    fd = np.array([(f(x0.at[i].add(h)) - f(x0.at[i].add(-h))) / (2 * h) for i in range(6)])
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6)


def test_bad_input():
    with pytest.raises(QFTInputError, match="specs.type"):
        Spec("robustness", Weight(1.0))
    with pytest.raises(QFTInputError, match="weight"):
        Weight.parse(-1.0, "specs[0].weight")
    with pytest.raises(QFTInputError):
        compute_bounds(random_template(0), [], phase_grid())


def test_outline_reduction_matches_every_point_bounds():
    """A 4000-point template reduced to its 512-point Nichols outline gives the same per-point
    spec bounds as the every-point computation (maximum modulus principle), to 0.1 dB."""
    T = box_template(11, 4000, np.exp(0.2 - 1j * 2.2), 0.5, 0.5)
    specs = random_specs(3)[:4]
    phases = phase_grid(10.0)
    red = compute_bounds(T, specs, phases, max_points=512)
    full = compute_bounds(T, specs, phases, max_points=None)
    assert red.meta["n_points_used"]["per_point_specs"] == 512
    for a, b in ((red.lo_db, full.lo_db), (red.hi_db, full.hi_db), (red.band_lo_db, full.band_lo_db),
                 (red.band_hi_db, full.band_hi_db)):
        both = (np.abs(a) < BIG_DB) & (np.abs(b) < BIG_DB)
        assert np.array_equal(np.abs(a) < BIG_DB, np.abs(b) < BIG_DB)
        assert np.max(np.abs(a - b)[both], initial=0.0) < 0.1


# ------------------------------------------------------------------- exact tracking bounds
from hypothesis import example, given, settings, strategies as st  # noqa: E402

from qftjax.bounds import EDGE_REL  # noqa: E402


def _spread_violation(rel, L0, d2):
    """max_i|T_i|² − d2·min_j|T_j|² (relative to d2·min_j|T_j|²) for nominal loops L0 (M,) and
    template points rel (N,), straight from T = L/(1 + L) (brute force)."""
    L = L0[:, None] * rel[None, :]
    t2 = np.abs(L) ** 2 / np.abs(1 + L) ** 2
    return (t2.max(1) - d2 * t2.min(1)) / (d2 * t2.min(1))


def _const_tracking(delta_db):
    """Tracking spec with a constant allowed spread |TU|/|TL| = delta_db."""
    return Spec("tracking", upper=tf([10 ** (delta_db / 20)], [1.0]), lower=tf([1.0], [1.0]))


def _pair_peaks(rel, phi, d2):
    """Per ordered pair (i, j) that forbids something at phase phi: an x = |L0| inside its
    forbidden interval (where |T_i|² − d2|T_j|² peaks, or 1e-12 when it starts at x = 0), from
    the multiplied-out quadratic (used only to bracket the roots)."""
    r, th = np.abs(rel), np.angle(rel)
    c = np.cos(phi + th)
    out = []
    for i in range(rel.size):
        for j in range(rel.size):
            a = r[i] ** 2 * r[j] ** 2 * (1 - d2)
            b = 2 * r[i] * r[j] * (r[i] * c[j] - d2 * r[j] * c[i])
            cc = r[i] ** 2 - d2 * r[j] ** 2
            xs = -b / (2 * a)
            if i != j and xs <= 0 and cc > 0:  # forbidden from x = 0 up
                out.append((i, j, 1e-12))
            elif i != j and xs > 0 and a * xs * xs + b * xs + cc > 0:
                out.append((i, j, xs))
    return out


def _pair_edges(rel, phi, d2, i, j, xs):
    """Edges (x) of pair (i, j)'s forbidden interval by root-finding on |T_i|² − d2|T_j|² itself."""
    from scipy.optimize import brentq

    def g(lx):
        L = np.exp(lx) * np.exp(1j * phi) * rel[[i, j]]
        t2 = np.abs(L) ** 2 / np.abs(1 + L) ** 2
        return t2[0] / t2[1] - d2
    lxs = np.log(xs)
    if g(lxs) <= 0:  # the quadratic's peak is positive only by rounding: nothing forbidden
        return None
    lo = brentq(g, lxs - 60, lxs, xtol=1e-15, rtol=1e-15) if g(lxs - 60) < 0 else -np.inf
    hi = brentq(g, lxs, lxs + 60, xtol=1e-15, rtol=1e-15)
    return np.exp(lo), np.exp(hi)


def test_tracking_critical_point_is_forbidden():
    """Regression: type-1 plant k/(s(s+a)), k, a in [1, 10], textbook TU/TL at 100 rad/s. The old
    0.5 dB scan stepped over the narrow forbidden region around L0 = -1 (the nominal T is
    unbounded there) and reported phase -180 deg, 0 dB as allowed."""
    w = np.array([100.0])
    k, a = (g.ravel() for g in np.meshgrid(np.linspace(1, 10, 10), np.linspace(1, 10, 10)))
    s = 1j * w[:, None]
    pts = np.concatenate([3.0 / (s * (s + 3.0)), k / (s * (s + a))], axis=1)
    T = template_from_points(w, pts)
    B = compute_bounds(T, [Spec("tracking", upper=TU, lower=TL)], phase_grid(1.0))
    assert not B.allowed(0, np.array([-180.0]), np.array([0.0]))[0]
    d2 = Spec("tracking", upper=TU, lower=TL).weight_at(w)[0] ** 2
    mags = np.linspace(-60, 60, 24001)
    for phi in (-190.0, -180.0, -175.0):
        ok = B.allowed(0, np.full(mags.shape, phi), mags)
        L0 = 10 ** (mags[ok] / 20) * np.exp(1j * np.radians(phi))
        assert np.all(_spread_violation(T.relative[0], L0, d2) <= 1e-9), phi


@st.composite
def narrow_gap_case(draw):
    """A few-point template and a spread for which the widest pair band at one grid phase is
    0.01-0.5 dB wide (the narrowest features a magnitude scan steps over)."""
    n = draw(st.integers(2, 5))
    mag = draw(st.lists(st.floats(-6.0, 6.0), min_size=n - 1, max_size=n - 1))
    ph = draw(st.lists(st.floats(-0.6, 0.6), min_size=n - 1, max_size=n - 1))
    rel = np.concatenate([[1.0], 10 ** (np.array(mag) / 20) * np.exp(1j * np.array(ph))])
    phi = np.radians(draw(st.sampled_from(np.arange(-360.0, 1.0, 5.0))))
    width = draw(st.floats(0.01, 0.5))
    return rel, phi, width


def _widest_band_db(rel, phi, d2):
    widths = [0.0]
    for i, j, xs in _pair_peaks(rel, phi, d2):
        e = _pair_edges(rel, phi, d2, i, j, xs)
        if e is None:
            continue
        lo, hi = e
        widths.append(20 * np.log10(hi / lo) if lo > 0 else np.inf)
    return max(widths)


def _delta_for_width(rel, phi, width_db):
    """Allowed spread (dB) at which the widest pair band at phi is width_db wide (bisection: the
    band shrinks as the allowed spread grows)."""
    a, b = 0.01, 200.0
    if _widest_band_db(rel, phi, 10 ** (b / 10)) >= width_db:
        return None
    for _ in range(60):
        m = 0.5 * (a + b)
        a, b = (m, b) if _widest_band_db(rel, phi, 10 ** (m / 10)) > width_db else (a, m)
    return 0.5 * (a + b)


@settings(max_examples=25, deadline=None)
@given(narrow_gap_case())
def test_tracking_never_allows_a_violating_magnitude(case):
    """Brute force: every magnitude the bounds call allowed meets the spread spec, on templates
    with 0.01-0.5 dB wide forbidden bands, sampled at 0.001 dB near every edge and pair band."""
    rel, phi, width = case
    delta = _delta_for_width(rel, phi, width)
    if delta is None:
        return
    d2 = 10 ** (delta / 10)
    T = template_from_points(np.array([1.0]), rel[None, :])
    phases = phase_grid(5.0)
    B = compute_bounds(T, [_const_tracking(delta)], phases)
    fine = np.arange(-1.0, 1.0, 0.001)
    for p in np.flatnonzero(np.abs(phases - np.degrees(phi)) <= 10.0):
        ph = np.radians(phases[p])
        centres = [20 * np.log10(xs) for *_, xs in _pair_peaks(rel, ph, d2)]
        edges = [e for e in (B.lo_db[0, 0, p], B.band_lo_db[0, 0, p], B.band_hi_db[0, 0, p]) if abs(e) < BIG_DB]
        mags = np.concatenate([np.linspace(-80, 80, 16001), *[cm + fine for cm in centres + edges],
                               np.array(edges), np.array(edges) + 1e-12, np.array(edges) - 1e-12])
        ok = B.allowed(0, np.full(mags.shape, phases[p]), mags)
        L0 = 10 ** (mags[ok] / 20) * np.exp(1j * ph)
        worst = _spread_violation(rel, L0, d2)
        assert np.all(worst <= 1e-12), (phases[p], mags[ok][np.argmax(worst)], worst.max())


def test_tracking_two_point_edges_are_the_pair_roots():
    """A 2-point template's bound edges equal the pair roots (found by root-finding on
    |T_i|² − d2|T_j|² itself, merged by sorting), widened by EDGE_REL towards the forbidden side:
    the lower bound is exact and the band is the hull of the rest, not conservative beyond that."""
    rng = np.random.default_rng(5)
    n_checked = 0
    for _ in range(20):
        rel = np.array([1.0, 10 ** (rng.uniform(-6, 6) / 20) * np.exp(1j * rng.uniform(-0.6, 0.6))])
        delta = rng.uniform(0.5, 20.0)
        d2 = 10 ** (delta / 10)
        phases = phase_grid(10.0)
        B = compute_bounds(template_from_points(np.array([1.0]), rel[None, :]), [_const_tracking(delta)], phases)
        for p, phd in enumerate(phases):
            pk = _pair_peaks(rel, np.radians(phd), d2)
            if not pk:
                assert B.lo_db[0, 0, p] == -BIG_DB and B.band_lo_db[0, 0, p] == -BIG_DB
                continue
            ivals = [e for e in (_pair_edges(rel, np.radians(phd), d2, i, j, xs) for i, j, xs in pk) if e]
            if not ivals:
                continue
            pieces = []  # the union, merged after sorting
            for s0, e0 in sorted(ivals):
                if pieces and s0 <= pieces[-1][1]:
                    pieces[-1][1] = max(pieces[-1][1], e0)
                else:
                    pieces.append([s0, e0])
            if pieces[0][0] == 0:
                assert abs(B.lo_db[0, 0, p] - 20 * np.log10(pieces[0][1] * (1 + EDGE_REL))) < 1e-9
                pieces = pieces[1:]
            else:
                assert B.lo_db[0, 0, p] == -BIG_DB
            if pieces:  # the band: the hull of the rest
                assert abs(B.band_lo_db[0, 0, p] - 20 * np.log10(pieces[0][0] * (1 - EDGE_REL))) < 1e-9
                assert abs(B.band_hi_db[0, 0, p] - 20 * np.log10(pieces[-1][1] * (1 + EDGE_REL))) < 1e-9
            else:
                assert B.band_lo_db[0, 0, p] == -BIG_DB
            n_checked += 1
    assert n_checked > 50


# ------------------------------------------------------------------- fast paths against references
from qftjax.bounds import (  # noqa: E402
    _extremes,
    _extremes_rows,
    _hull_candidates,
    _point_coeffs,
    _quadratic_allowed,
    normalise_bands,
    reduce_template,
    tracking_bounds,
    tracking_bounds_dense,
)


def _finite_diff_db(a, b):
    """Max |a − b| where either is finite, and whether both have the same finite pattern."""
    a, b = np.asarray(a), np.asarray(b)
    fin = (np.abs(a) < BIG_DB) | (np.abs(b) < BIG_DB)
    return float(np.max(np.abs(np.where(fin, a - b, 0.0)), initial=0.0)), np.array_equal(np.abs(a) < BIG_DB,
                                                                                           np.abs(b) < BIG_DB)


def _reference_point_spec(kind, rho, theta, pim, W, phases_rad):
    """The per-point spec bound computed straight from :func:`_point_coeffs` and
    :func:`_quadratic_allowed` (the previous, unfused implementation)."""
    cos_psi = np.cos(phases_rad[None, :, None] + theta[:, None, :])
    a, b, c = _point_coeffs(kind, W[:, None, None], jnp.asarray(cos_psi), pim[:, None, :])
    lo, hi, blo, bhi, empty = (np.asarray(x) for x in _quadratic_allowed(a, b, c))
    inv_r = (1.0 / rho)[:, None, :]
    LO = np.max(np.where(empty, np.inf, lo * inv_r), -1)
    HI = np.min(np.where(empty, 0.0, hi * inv_r), -1)
    has = bhi > 0
    BLO = np.min(np.where(has, blo * inv_r, np.inf), -1)
    BHI = np.max(np.where(has, bhi * inv_r, 0.0), -1)

    def db(x):
        ok = (x > 0) & np.isfinite(x)
        with np.errstate(divide="ignore"):
            return np.where(ok, 20 * np.log10(np.where(ok, x, 1.0)), np.where(x <= 0, -BIG_DB, BIG_DB))
    nb = ~(BLO < BHI)
    return db(LO), db(HI), np.where(nb, -BIG_DB, db(BLO)), np.where(nb, -BIG_DB, db(BHI))


@pytest.mark.parametrize("seed", range(3))
def test_fused_point_specs_match_unfused_reference(seed):
    """All per-point specs in one fused kernel (with repeated points dropped) give the bounds of
    the unfused closed form to 1e-9 dB, with the same finite/infinite pattern."""
    T = random_template(seed, n=40)
    pts = np.concatenate([T.points, T.points[:, 5:12]], axis=1)  # repeated points
    T = template_from_points(OMEGAS, pts)
    specs = random_specs(seed)[:4] + [Spec("stability", Weight(0.8)), Spec("control_effort", Weight(1e-3))]
    phases = phase_grid(3.0)
    B = compute_bounds(T, specs, phases, max_points=None)
    rel = T.relative
    for s, spec in enumerate(specs):
        ref = _reference_point_spec(spec.kind, np.abs(rel), np.angle(rel), np.abs(T.points), spec.weight_at(OMEGAS),
                                    np.radians(phases))
        ref = normalise_bands(*(r[None] for r in ref))
        for a, b in zip((B.lo_db[s], B.hi_db[s], B.band_lo_db[s], B.band_hi_db[s]), ref):
            d, same = _finite_diff_db(a, b[0])
            assert same and d <= 1e-9, (spec.kind, d)


def test_extremes_rows_match_lexsort_version():
    rng = np.random.default_rng(0)
    for trial in range(200):
        K, n, nb = rng.integers(1, 4), rng.integers(1, 50), rng.integers(1, 30)
        key, val = rng.normal(size=(K, n)), rng.normal(size=(K, n))
        if trial % 3 == 0:
            val = np.round(val)  # ties
        if trial % 5 == 0:
            key = np.round(2 * key)
        if trial % 7 == 0:
            key[:] = 1.0  # zero span
        expected = np.stack([_extremes(key[k], val[k], nb) for k in range(K)])
        assert np.array_equal(_extremes_rows(key, val, nb), expected)


def test_hull_candidates_keep_the_farthest_point_from_everywhere():
    """Dropped points are never the (strictly) farthest from any query point, on random, clustered,
    duplicated, collinear and tiny point sets."""
    rng = np.random.default_rng(1)
    sets = [rng.normal(size=40) + 1j * rng.normal(size=40),
            np.exp(rng.uniform(-0.5, 0.5, 300) + 1j * rng.uniform(-0.4, 0.4, 300)),
            np.repeat(rng.normal(size=6) + 1j * rng.normal(size=6), 3),
            np.linspace(0, 1, 9) * (1 + 2j) + 0.3,
            np.array([1.0, 2.0 + 1j]), np.array([1.0, 1j, -1.0]),
            1.0 / (np.exp(rng.uniform(-0.3, 0.3, 128) + 1j * rng.uniform(-0.5, 0.5, 128)))]
    for w in sets:
        kept = _hull_candidates(w)
        assert kept.size <= w.size and np.all(np.diff(kept) > 0)
        q = 5 * (rng.normal(size=2000) + 1j * rng.normal(size=2000)) + w.mean()
        d_all = np.abs(w[None, :] - q[:, None]).max(1)
        d_kept = np.abs(w[kept][None, :] - q[:, None]).max(1)
        assert np.array_equal(d_all, d_kept)
    assert _hull_candidates(sets[1]).size < 60  # it does reduce a filled template


def _tracking_case(seed):
    rng = np.random.default_rng(seed)
    kind = seed % 3
    n = [6, 40, 400][kind]
    K = 3
    base = np.exp(rng.normal(0, 1.0, (K, 1)) + 1j * rng.uniform(-np.pi, 0, (K, 1)))
    spread = rng.uniform(0.05, 0.8, 2)
    rel = np.exp(rng.uniform(-spread[0], spread[0], (K, n)) + 1j * rng.uniform(-spread[1], spread[1], (K, n)))
    rel[:, 0] = 1.0
    if kind == 1:
        rel[:, 20:30] = rel[:, 0:10]  # repeated points
    delta = rng.uniform(0.01, 30.0, K)
    delta[rng.integers(K)] = -0.5 if seed % 4 == 0 else delta[0]  # an infeasible frequency now and then
    return base * rel, delta


@pytest.mark.parametrize("seed", range(12))
def test_reduced_tracking_pairs_match_all_pairs(seed):
    """The exact pair reduction (distinct points × hull candidates) gives the bounds of the
    unreduced all-pairs computation on random templates, to 1e-9 dB with the same pattern."""
    pts, delta = _tracking_case(seed)
    rel = pts / pts[:, :1]
    keep = reduce_template(rel, 128)
    rm = np.take_along_axis(20 * np.log10(np.abs(rel)), keep, 1)
    th = np.take_along_axis(np.angle(rel), keep, 1)
    ph = np.radians(phase_grid(2.0))
    ap = np.array([True, True, seed % 2 == 0])
    fast = tracking_bounds(rm, th, delta, ap, ph)
    dense = tracking_bounds_dense(jnp.asarray(rm), jnp.asarray(th), jnp.asarray(delta), jnp.asarray(ap), jnp.asarray(ph))
    for a, b in zip(fast, dense):
        d, same = _finite_diff_db(a, b)
        assert same and d <= 1e-9, (seed, d)


@settings(max_examples=25, deadline=None)
@given(narrow_gap_case())
@example(case=(np.array([1.0, 1.00000115 + 0j]), -2 * np.pi, 0.5))   # next to the critical point
def test_reduced_tracking_matches_all_pairs_on_narrow_gaps(case):
    """Same comparison on the few-point templates with 0.01-0.5 dB wide forbidden bands. Where the
    two differ by more than 1e-9 dB the edge must be ill-conditioned: between the two edges the
    spread spec is met or violated only by what a change of |L| by their gap can move it
    (d ln|T|^2 / d ln|L| = 2 Re 1/(1+L), at most 2/|1+L|: large next to the critical point) plus
    rounding (1e-12), as when the allowed spread equals r_i/r_j and the edge sits at x -> 0."""
    rel, phi, width = case
    delta = _delta_for_width(rel, phi, width)
    if delta is None:
        return
    phases = phase_grid(1.0)
    ph = np.radians(phases)
    args = (20 * np.log10(np.abs(rel))[None], np.angle(rel)[None], np.array([delta]), np.array([True]), ph)
    fast = [np.asarray(a) for a in tracking_bounds(*args)]
    dense = [np.asarray(a) for a in tracking_bounds_dense(*(jnp.asarray(a) for a in args))]
    d2 = 10 ** (delta / 10)
    for a, b in zip(fast, dense):
        assert _finite_diff_db(a, b)[1], "finite pattern differs"
        for p in np.flatnonzero(np.abs(a[0] - b[0]) > 1e-9):
            mags = np.linspace(min(a[0, p], b[0, p]), max(a[0, p], b[0, p]), 41)
            L0 = 10 ** (mags / 20) * np.exp(1j * ph[p])
            gap = abs(a[0, p] - b[0, p]) * np.log(10) / 20               # |L| change, natural-log units
            tol = 1e-12 + 2 * 2 * gap / np.min(np.abs(1 + L0[:, None] * rel[None, :]))
            assert np.max(np.abs(_spread_violation(rel, L0, d2))) <= tol, (phases[p], a[0, p], b[0, p], tol)
