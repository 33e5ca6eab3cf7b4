"""The global bracket's enclosures (experiments/benchmarks/global_bracket.py) against brute force:
every enclosure must contain the exact values at points sampled inside its box, a discarded box
must hold no feasible point, and the bracket's lower end must not exceed a brute-force grid's
best feasible point."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qftjax

qftjax.enable_x64()

from experiments.benchmarks import global_bracket as gb  # noqa: E402
from optimize.loop import realised_freqresp  # noqa: E402
from optimize.structures import PAPER_CONTROLLER, Structure  # noqa: E402
from qftjax.loop import SampledLoop  # noqa: E402

TOL = 1e-9


def _boxes(rng, centre, n, width):
    c = centre + rng.normal(0, 1.0, (n, centre.size))
    w = width * rng.random((n, centre.size))
    return c - w, c + w


def _inside(rng, lo, hi, k):
    return lo[:, None] + (hi - lo)[:, None] * rng.random((lo.shape[0], k, lo.shape[1]))


@pytest.mark.parametrize("structure,disc", [
    (PAPER_CONTROLLER, None),
    (PAPER_CONTROLLER, SampledLoop(400.0, 20.0, computation_delay_samples=1)),
    (Structure(0, 1, 1), None),
    (Structure(1, 2, 2), SampledLoop(400.0, None)),
    (Structure(1, 2, 0, proper=True), SampledLoop(400.0, 20.0, filter_mode="error")),
])
def test_controller_sector_holds_the_exact_response(structure, disc):
    rng = np.random.default_rng(1)
    w = np.geomspace(0.05, 900.0, 23)
    lo, hi = _boxes(rng, np.zeros(structure.n_params), 40, 0.7)
    M_lo, M_hi, P_lo, P_hi, full = (np.asarray(a) for a in gb.controller_sector(structure, jnp.asarray(lo),
                                                                                  jnp.asarray(hi), w, disc))
    pts = _inside(rng, lo, hi, 50)
    flat = jnp.asarray(pts.reshape(-1, lo.shape[1]))
    C = np.asarray(jax.vmap(lambda th: realised_freqresp(structure, th, w, disc))(flat))
    C = C.reshape(pts.shape[:2] + (w.size,))
    logm = np.log(np.abs(C))
    assert np.all(logm >= M_lo[:, None] - TOL) and np.all(logm <= M_hi[:, None] + TOL)
    # phase: the sector's interval holds the angle modulo 2π (unless it is the full circle)
    mid = 0.5 * (P_lo + P_hi)[:, None]
    rel = np.angle(C * np.exp(-1j * mid))
    half = 0.5 * (P_hi - P_lo)[:, None]
    ok = (np.abs(rel) <= half + TOL) | full[:, None]
    assert np.all(ok)


def test_one_plus_extremes_match_a_dense_sampling():
    rng = np.random.default_rng(2)
    n = 300
    R_lo = np.exp(rng.uniform(-3, 2, n))
    R_hi = R_lo * np.exp(rng.uniform(0, 2, n))
    T_lo = rng.uniform(-7, 3, n)
    T_hi = T_lo + rng.uniform(0, 6, n)
    dmin, dmax = (np.asarray(a) for a in gb._one_plus_extremes(jnp.asarray(R_lo), jnp.asarray(R_hi),
                                                               jnp.asarray(T_lo), jnp.asarray(T_hi),
                                                               jnp.zeros(n, bool)))
    r = R_lo[:, None, None] + (R_hi - R_lo)[:, None, None] * np.linspace(0, 1, 201)[None, :, None]
    t = T_lo[:, None, None] + (T_hi - T_lo)[:, None, None] * np.linspace(0, 1, 401)[None, None, :]
    d = np.abs(1 + r * np.exp(1j * t)).reshape(n, -1)
    assert np.all(dmin <= d.min(1) + 1e-12) and np.all(dmax >= d.max(1) - 1e-12)
    # and tight: the dense sampling comes within its resolution of the exact extremes
    assert np.max(d.min(1) - dmin) < 0.05 * np.max(R_hi) and np.max(dmax - d.max(1)) < 0.05 * np.max(R_hi)


def test_interval_extremes_of_a_periodic_piecewise_linear_function():
    rng = np.random.default_rng(3)
    p0, n = -360.0, 181
    step = 360.0 / (n - 1)
    vals = rng.normal(0, 1, (5, n))
    vals[:, -1] = vals[:, 0]
    a = rng.uniform(-900, 500, (5, 40))
    b = a + rng.uniform(0, 359, (5, 40))
    vmin, vmax = (np.asarray(x) for x in gb._interval_extremes(jnp.asarray(vals[:, None, :]).reshape(5, 1, n)
                                                               .repeat(40, 1), p0, step, jnp.asarray(a),
                                                               jnp.asarray(b), jnp.zeros((5, 40), bool)))
    grid = p0 + step * np.arange(n)
    for i in range(5):
        for j in range(40):
            x = np.linspace(a[i, j], b[i, j], 4001)       # with every grid node inside [a, b]
            k0 = np.ceil((a[i, j] - p0) / step)
            x = np.concatenate([x, p0 + step * np.arange(k0, k0 + 200)])
            x = x[(x >= a[i, j]) & (x <= b[i, j])]
            y = np.interp(p0 + np.mod(x - p0, 360.0), grid, vals[i])
            assert vmin[i, j] <= y.min() + 1e-12 and vmax[i, j] >= y.max() - 1e-12
            assert vmin[i, j] >= y.min() - 1e-9 and vmax[i, j] <= y.max() + 1e-9


@pytest.fixture(scope="module")
def integrator_problem():
    from optimize.constraints import build_problem
    from optimize.qft_tuner import options_from_config, template_samples, tuner_box
    from qftjax.uncertainty import bucket_size, n_samples, pad_samples
    from sims.study import load_study
    cfg = load_study("textbook_integrator").problem
    structure, opts = options_from_config(cfg, cfg.tune)
    samples = template_samples(cfg.plant, opts.n_sobol, opts.seed)
    padded = pad_samples(samples, bucket_size(n_samples(samples)))
    problem = build_problem(structure, cfg.plant, list(cfg.specs), padded, cfg.frequencies_rad_s, None, 60,
                            prefilter=None)
    lo, hi = tuner_box(structure, None, cfg.plant.nominal(), cfg.frequencies_rad_s, opts)
    return structure, problem, lo, hi


def _relaxed_margin_fn(structure, problem):
    from optimize.constraints import constraint_fn
    keep = jnp.asarray([lab[1] != "nominal_stability" for lab in problem.labels])
    fn = constraint_fn(structure, None)
    return jax.jit(jax.vmap(lambda th: jnp.min(jnp.where(keep, fn(th, problem.data), jnp.inf))))


def _grid(lo, hi, n):
    axes = [np.linspace(a, b, n) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, lo.size)


def test_discarded_boxes_hold_no_feasible_point(integrator_problem):
    structure, problem, lo, hi = integrator_problem
    margin = _relaxed_margin_fn(structure, problem)
    # boxes around the feasible points of a coarse grid, where discarding is delicate
    g = _grid(np.array([-1.0, -2.0, -1.0]), np.array([2.0, 3.0, 4.0]), 14)
    feas = g[np.asarray(margin(jnp.asarray(g))) >= 0]
    assert feas.shape[0] > 5
    rng = np.random.default_rng(4)
    c = feas[rng.integers(0, feas.shape[0], 256)]
    w = np.exp(rng.uniform(np.log(0.01), np.log(0.8), (256, 1))) * rng.random((256, 3))
    bl, bh = c - w + rng.normal(0, 0.3, c.shape), c + w + rng.normal(0, 0.3, c.shape)
    bl, bh = np.minimum(bl, bh), np.maximum(bl, bh)
    refute = jax.jit(lambda a, b: gb.infeasible_boxes(structure, problem, a, b))
    bad, g_lo = (np.asarray(a) for a in refute(jnp.asarray(bl), jnp.asarray(bh)))
    assert 0 < bad.sum() < bad.size
    pts = _inside(rng, bl[bad], bh[bad], 64).reshape(-1, 3)
    m = np.asarray(margin(jnp.asarray(pts)))
    assert np.all(m < 0), f"{int(np.sum(m >= 0))} feasible points inside discarded boxes"
    # the gain contraction: below the least gain it leaves, a kept box holds no feasible point
    cut = ~bad & (g_lo > bl[:, 0] + 1e-6)
    assert cut.sum() > 5
    low_hi = bh.copy()
    low_hi[:, 0] = g_lo - 1e-9
    pts = _inside(rng, bl[cut], low_hi[cut], 64).reshape(-1, 3)
    m = np.asarray(margin(jnp.asarray(pts)))
    assert np.all(m < 0), f"{int(np.sum(m >= 0))} feasible points below the contracted gain"


def test_bracket_lower_end_is_below_a_brute_force_grid(integrator_problem):
    structure, problem, lo, hi = integrator_problem
    margin = _relaxed_margin_fn(structure, problem)
    # brute force over the region where the feasible designs are (found by the grid above)
    blo, bhi = np.array([-1.0, -2.0, -1.0]), np.array([2.0, 3.0, 4.0])
    g = _grid(blo, bhi, 36)
    m = np.asarray(margin(jnp.asarray(g)))
    assert np.any(m >= 0)
    best = float(np.min(g[m >= 0, 0]))
    bb = gb.branch_and_bound(structure, problem, blo, bhi, best + 1e-9, max_boxes=6000, batch=128)
    assert np.log(bb["lower_hf_gain"]) <= best + 1e-12
    assert np.log(bb["upper_hf_gain"]) <= best + 1e-9
    # the bracket is a real one: its lower end is not the box's lower edge
    assert np.log(bb["lower_hf_gain"]) > blo[0] + 0.5


def test_unstable_boxes_hold_only_unstable_loops():
    """Boxes the Hurwitz test discards (paper plant, paper structure and a proper one) hold no
    point whose continuous nominal loop has every root in the closed left half-plane."""
    from types import SimpleNamespace

    from optimize.loop import closed_loop_poly, stability_margin
    rng = np.random.default_rng(5)
    inertia, tau = 0.029, 0.03
    lp = SimpleNamespace(nP=jnp.asarray([1.0]), dP=jnp.asarray([inertia * tau, inertia, 0.0, 0.0]))
    wide = SimpleNamespace(nP=jnp.asarray([60.0]), dP=jnp.asarray([1.0, 11.0, 10.0]))   # textbook_wide_gain, k = 6
    for structure, centre, plant in ((PAPER_CONTROLLER, np.log([0.35, 1.3, 3.6]), lp),
                                     (Structure(1, 2, 1, proper=False), np.log([0.35, 1.3, 3.6, 80.0]), lp),
                                     (Structure(1, 2, 2), np.log([2.7, 0.96, 0.96, 0.4, 24.6]), wide),
                                     (Structure(1, 2, 2), np.array([-11.5, 4.3, 4.7, -3.0, -1.5]), wide)):
        c = centre + rng.normal(0, 1.2, (400, centre.size))
        w = np.exp(rng.uniform(np.log(1e-3), np.log(0.5), (400, 1))) * rng.random((400, centre.size))
        bl, bh = c - w, c + w
        bad = np.asarray(gb.unstable_boxes(structure, plant, jnp.asarray(bl), jnp.asarray(bh)))
        assert 10 < bad.sum() < bad.size
        pts = _inside(rng, bl[bad], bh[bad], 32).reshape(-1, centre.size)
        marg = jax.vmap(lambda th, st=structure, q=plant:
                        stability_margin(closed_loop_poly(st, th, q.nP, q.dP, None), False))
        m = np.asarray(marg(jnp.asarray(pts)))
        assert np.all(m < 0), f"{int(np.sum(m >= 0))} stable loops inside boxes called unstable"


def test_split_smear_skips_roots_far_below_every_frequency():
    """The bisection's side: a real root far below every problem frequency moves no response
    (smear ~ 0), one inside or above the band moves it fully; other entries keep their width."""
    structure = Structure(1, 2, 0)                      # gain, two real zeros
    dims = gb.real_root_dims(structure)
    assert dims.tolist() == [False, True, True]
    lo = np.array([[0.0, np.log(1e-6) - 1.0, np.log(1.0) - 1.0]])
    hi = lo + 2.0
    s = gb.split_smear(lo, hi, np.ones(3), dims, 1e-3)[0]
    z_far = np.exp(hi[0, 1])
    z_in = np.exp(hi[0, 2])
    np.testing.assert_allclose(s, [2.0, 2.0 * z_far / np.hypot(1e-3, z_far), 2.0 / np.sqrt(1 + (1e-3 / z_in) ** 2)],
                               rtol=1e-12)
    assert s[1] < 0.01 * s[2] and int(np.argmax(s)) == 0
    big = gb.split_smear(np.array([[0.0, 500.0, -800.0]]), np.array([[1.0, 900.0, -790.0]]), np.ones(3), dims, 1e-3)
    assert np.all(np.isfinite(big)) and big[0, 1] == pytest.approx(400.0)
    assert big[0, 2] == pytest.approx(0.0, abs=1e-300)


def _hurwitz_minors(c: np.ndarray) -> list:
    """Leading principal minors Δ_1..Δ_n of the Hurwitz matrix of c (descending, c[0] > 0)."""
    n = c.size - 1
    H = np.array([[c[2 * j - i + 1] if 0 <= 2 * j - i + 1 <= n else 0.0 for j in range(n)] for i in range(n)])
    return [np.linalg.det(H[:k, :k]) for k in range(1, n + 1)]


def test_hurwitz_test_of_point_boxes_matches_numpy_determinants():
    """On boxes shrunk to points, unstable_boxes says 'unstable' exactly when the characteristic
    polynomial has a coefficient of the wrong sign or a Hurwitz minor Δ2..Δ4 below zero (numpy
    determinants of the Hurwitz matrix); every such point has a root in the right half-plane."""
    from types import SimpleNamespace

    from optimize.loop import closed_loop_poly
    wide = SimpleNamespace(nP=jnp.asarray([60.0]), dP=jnp.asarray([1.0, 11.0, 10.0]))
    structure = Structure(1, 2, 2)
    rng = np.random.default_rng(9)
    th = np.log([2.7, 0.96, 0.96, 0.4, 24.6]) + rng.normal(0, 2.5, (300, 5))
    bad = np.asarray(gb.unstable_boxes(structure, wide, jnp.asarray(th), jnp.asarray(th)))
    n_minor = 0
    for t, b in zip(th, bad):
        c = np.asarray(closed_loop_poly(structure, jnp.asarray(t), wide.nP, wide.dP, None), float)
        c = np.trim_zeros(c, "f")
        c = c / c[0]
        D = _hurwitz_minors(c)
        sign_fail = np.any(c < 0)
        minor_fail = any(d < -1e-9 * max(1.0, abs(d)) for d in D[1:min(4, c.size - 2)])
        n_minor += bool(minor_fail and not sign_fail)
        if b:
            assert sign_fail or minor_fail
            assert np.max(np.roots(c).real) > -1e-9
        elif not (sign_fail or minor_fail):
            continue
        else:                       # a point the test keeps must be one within rounding of Δ = 0
            assert min(D[1:min(4, c.size - 2)]) > -1e-6 * max(1.0, float(np.max(np.abs(c))) ** 2)
    assert bad.sum() > 20 and n_minor > 5
