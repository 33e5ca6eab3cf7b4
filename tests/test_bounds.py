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
