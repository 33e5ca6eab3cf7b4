"""qftjax.fuzzy: exact Mamdani defuzzification against scikit-fuzzy and dense numerical references."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skfuzzy as fz

from qftjax import fuzzy as F
from qftjax.errors import QFTInputError

# Output tolerance: 1e-6 of the output range (normalised universe [-1, 1] has range 2).
TOL = 1e-6 * 2.0


# ----------------------------------------------------------------------------- references
def _sk_mfs(bp, grid):
    """The five labels as scikit-fuzzy MFs on ``grid`` (shoulders as trapmf beyond the grid)."""
    bp = np.asarray(bp)
    out = [fz.trapmf(grid, [grid[0] - 1, grid[0] - 1, bp[0], bp[1]])]
    out += [fz.trimf(grid, [bp[i - 1], bp[i], bp[i + 1]]) for i in range(1, 4)]
    out.append(fz.trapmf(grid, [bp[3], bp[4], grid[-1] + 1, grid[-1] + 1]))
    return out


def _universe(ctrl):
    """Output universe: the configured range widened to contain every output breakpoint."""
    lo, hi = ctrl.out_range
    return min(lo, float(ctrl.out_bp[0])), max(hi, float(ctrl.out_bp[-1]))


class SkfuzzyRef:
    """The same controller built from scikit-fuzzy primitives (fine output universe).

    Inputs are clipped to the input universe before fuzzification, as skfuzzy's control system
    does (``clip_to_bounds``), so the shoulders saturate. The output universe has 20001 points
    (step 1e-4) plus the MF breakpoints; skfuzzy's piecewise-linear centroid then errs < ~1e-7.
    """

    def __init__(self, ctrl, n_out=20001):
        self.c = ctrl
        self.ug = np.union1d(np.linspace(-3, 3, 601),
                             np.r_[np.asarray(ctrl.err_bp), np.asarray(ctrl.rate_bp)])
        lo, hi = _universe(ctrl)
        uo = np.union1d(np.linspace(lo, hi, n_out), np.asarray(ctrl.out_bp))
        self.uo = uo[(uo >= lo) & (uo <= hi)]
        self.mf_e = _sk_mfs(ctrl.err_bp, self.ug)
        self.mf_r = _sk_mfs(ctrl.rate_bp, self.ug)
        self.mf_o = _sk_mfs(ctrl.out_bp, self.uo)

    def firing(self, e, r):
        xe = np.clip(float(self.c.err_gain) * e, self.ug[0], self.ug[-1])
        xr = np.clip(float(self.c.rate_gain) * r, self.ug[0], self.ug[-1])
        me = [fz.interp_membership(self.ug, m, xe) for m in self.mf_e]
        mr = [fz.interp_membership(self.ug, m, xr) for m in self.mf_r]
        return np.minimum(np.array(me)[:, None], np.array(mr)[None, :])

    def aggregate(self, e, r):
        f = self.firing(e, r)
        agg = np.zeros_like(self.uo)
        for i in range(5):
            for j in range(5):
                agg = np.fmax(agg, np.fmin(f[i, j], self.mf_o[self.c.rules[i][j] + 2]))
        return agg

    def __call__(self, e, r, mode="centroid"):
        return fz.defuzz(self.uo, self.aggregate(e, r), mode)


def _np_mfs(bp, y):
    """(5, ...) memberships by numpy interpolation (shoulders saturate)."""
    bp = np.asarray(bp, dtype=float)
    return np.array([np.interp(y, bp[:2], [1, 0]),
                     *[np.interp(y, bp[i - 1:i + 2], [0, 1, 0]) for i in (1, 2, 3)],
                     np.interp(y, bp[3:], [0, 1])])


def dense_reference(ctrl, e, r, method, n=200001):
    """Independent dense-grid (trapezoid rule) defuzzification, pure numpy."""
    lo, hi = _universe(ctrl)
    y = np.linspace(lo, hi, n)
    mu = _np_mfs(ctrl.out_bp, y)
    fe = _np_mfs(ctrl.err_bp, float(ctrl.err_gain) * e)
    fr = _np_mfs(ctrl.rate_bp, float(ctrl.rate_gain) * r)
    firing = np.minimum(fe[:, None], fr[None, :])
    labels = np.asarray(ctrl.rules) + 2
    if method == "centre_of_sums":
        s = sum(np.minimum(firing[i, j], mu[labels[i, j]]) for i in range(5) for j in range(5))
    else:
        w = [max([firing[i, j] for i in range(5) for j in range(5) if labels[i, j] == k],
                 default=0.0) for k in range(5)]
        s = np.max(np.minimum(np.array(w)[:, None], mu), axis=0)
    area = np.trapezoid(s, y)
    if method == "bisector":
        cum = np.concatenate([[0], np.cumsum((s[1:] + s[:-1]) / 2 * np.diff(y))])
        return float(np.interp(area / 2, cum, y))
    return float(np.trapezoid(s * y, y) / area)


def _random_ctrl(seed, method="centroid", unused_labels=False):
    rng = np.random.default_rng(seed)

    def bp(spread):
        while True:
            b = np.sort(rng.uniform(-spread, spread, 5))
            if np.min(np.diff(b)) > 0.02:
                return b
    if unused_labels:   # rule table that never uses NB and PS (they never fire)
        rules = rng.choice([-1, 0, 2], size=(5, 5))
    else:
        rules = rng.integers(-2, 3, (5, 5))
    return F.make_controller(bp(1.5), bp(1.5), bp(1.25), rng.uniform(0.2, 2.0),
                             rng.uniform(0.2, 2.0), rng.uniform(0.5, 3.0), rng.uniform(-1, 1),
                             rules=tuple(tuple(int(v) for v in row) for row in rules),
                             defuzz=method)


def _inputs(seed, n, ctrl):
    """Random inputs covering the universes, beyond them (up to 2x), plus exact breakpoints."""
    rng = np.random.default_rng(seed)
    ge, gr = float(ctrl.err_gain), float(ctrl.rate_gain)
    e = rng.uniform(-2.0, 2.0, n) / ge
    r = rng.uniform(-2.0, 2.0, n) / gr
    e[:5], r[5:10] = np.asarray(ctrl.err_bp) / ge, np.asarray(ctrl.rate_bp) / gr
    e[10], r[10], e[11], r[11] = 1e3, -1e3, -50.0 / ge, 50.0 / gr
    return e, r


@jax.jit
def _batch_normalised(ctrl, e, r):
    return jax.vmap(ctrl.normalised)(e, r)


# ----------------------------------------------------------------------------- tests
def test_recon_rule_table_and_quoted_rule():
    rules = F.recon_rules()
    assert rules[2][4] == 1                 # error ZR, rate PB -> PS (the paper's quoted rule)
    assert rules[2][2] == 0 and rules[0][0] == -2 and rules[4][4] == 2
    assert rules[3][2] == 1 and rules[1][2] == -1 and rules[4][3] == 2   # halves away from zero
    r = np.asarray(rules)
    assert np.array_equal(r, r.T) and np.array_equal(r, -r[::-1, ::-1])


def test_memberships_partition_shoulders_and_skfuzzy():
    rng = np.random.default_rng(1)
    bp = np.sort(rng.uniform(-1, 1, 5))
    x = np.r_[rng.uniform(-3, 3, 500), bp, -1e6, 1e6]
    mu = np.asarray(F.memberships(jnp.asarray(bp), jnp.asarray(x)))
    np.testing.assert_allclose(mu.sum(-1), 1.0, atol=1e-12)      # strong partition
    assert np.all(mu[x <= bp[0], 0] == 1.0) and np.all(mu[x >= bp[4], 4] == 1.0)
    grid = np.union1d(np.linspace(-3, 3, 601), bp)
    inside = np.abs(x) <= 3
    for k, m in enumerate(_sk_mfs(bp, grid)):
        ref = np.array([fz.interp_membership(grid, m, v) for v in x[inside]])
        np.testing.assert_allclose(mu[inside, k], ref, atol=1e-12)


@pytest.mark.parametrize("seed,unused", [(0, False), (1, True), (2, False)])
def test_centroid_matches_skfuzzy_random_controllers(seed, unused):
    ctrl = _random_ctrl(seed, unused_labels=unused)
    ref = SkfuzzyRef(ctrl)
    e, r = _inputs(100 + seed, 400, ctrl)
    got = np.asarray(_batch_normalised(ctrl, e, r))
    want = np.array([ref(a, b) for a, b in zip(e, r)])
    assert np.max(np.abs(got - want)) < TOL
    if unused:  # labels NB and PS never fire
        assert not np.any(np.isin(np.asarray(ctrl.rules), [-2, 1]))


def test_centroid_matches_skfuzzy_default_controller_physical_units():
    # x-axis defaults: error ±4 m, rate ±2 m/s, output ±15° (output range 30°).
    ctrl = F.make_controller(err_gain=0.25, rate_gain=0.5, out_gain=15.0)
    ref = SkfuzzyRef(ctrl)
    e, r = _inputs(7, 1000, ctrl)
    got = np.asarray(jax.jit(jax.vmap(ctrl))(e, r))
    want = 15.0 * np.array([ref(a, b) for a, b in zip(e, r)])
    assert np.max(np.abs(got - want)) < 1e-6 * 30.0
    assert np.all(np.abs(got) < 15.0)                 # centroid never reaches the universe ends


def test_bisector_matches_skfuzzy_and_dense_reference():
    ctrl = _random_ctrl(3, "bisector")
    ref = SkfuzzyRef(ctrl)
    e, r = _inputs(11, 120, ctrl)
    got = np.asarray(_batch_normalised(ctrl, e, r))
    want = np.array([ref(a, b, "bisector") for a, b in zip(e, r)])
    assert np.max(np.abs(got - want)) < TOL
    dense = np.array([dense_reference(ctrl, a, b, "bisector") for a, b in zip(e[:40], r[:40])])
    assert np.max(np.abs(got[:40] - dense)) < TOL


def test_centre_of_sums_and_centroid_match_dense_reference():
    for method in ("centre_of_sums", "centroid"):
        ctrl = _random_ctrl(4, method)
        e, r = _inputs(12, 60, ctrl)
        got = np.asarray(_batch_normalised(ctrl, e, r))
        dense = np.array([dense_reference(ctrl, a, b, method) for a, b in zip(e, r)])
        assert np.max(np.abs(got - dense)) < TOL, method
    # centre of sums differs from the centroid where clipped sets overlap
    c1, c2 = _random_ctrl(4, "centre_of_sums"), _random_ctrl(4, "centroid")
    assert np.max(np.abs(np.asarray(_batch_normalised(c1, e, r))
                         - np.asarray(_batch_normalised(c2, e, r)))) > 1e-3


def test_envelope_is_exact_vertex_set():
    # Between the returned vertices the aggregated set is linear: check midpoints and quarter
    # points, for the fast ordered construction and the generic candidate-set construction.
    rng = np.random.default_rng(5)
    for _ in range(30):
        bp = jnp.asarray(np.sort(rng.uniform(-1.2, 1.2, 5)))
        w = jnp.asarray(rng.uniform(0, 1, 5) * (rng.uniform(size=5) > 0.3))
        w = w.at[rng.integers(5)].set(w[rng.integers(5)])        # equal clip levels happen
        np.testing.assert_allclose(F._integrate_pl(*F.envelope(bp, w)),
                                   F._integrate_pl(*F.envelope_candidates(bp, w)), atol=1e-14)
        for env in (F.envelope, F.envelope_candidates):
            x, mu = env(bp, w)
            assert np.all(np.diff(np.asarray(x)) >= 0)
            lo, hi = F.universe(bp)
            assert float(x[0]) == float(lo) and float(x[-1]) == float(hi)
            for s in (0.25, 0.5):
                q = x[:-1] + s * (x[1:] - x[:-1])
                true = jnp.max(jnp.minimum(w, F.memberships(bp, q)), axis=-1)
                np.testing.assert_allclose(true, mu[:-1] + s * (mu[1:] - mu[:-1]), atol=1e-12)
            np.testing.assert_allclose(mu, jnp.max(jnp.minimum(w, F.memberships(bp, x)), -1),
                                       atol=1e-12)


def _fd_check(fun, x, eps=1e-6, rtol=2e-5, atol=1e-7):
    g = np.asarray(jax.grad(fun)(x))
    fd = np.array([(fun(x + eps * ei) - fun(x - eps * ei)) / (2 * eps)
                   for ei in np.eye(x.shape[0])])
    np.testing.assert_allclose(g, fd, rtol=rtol, atol=atol)
    return g


@pytest.mark.parametrize("method", F.DEFUZZ_METHODS)
def test_gradients_match_finite_differences(method):
    ctrl = _random_ctrl(6, method)
    leaves, treedef = jax.tree_util.tree_flatten(ctrl)
    sizes = [np.size(v) for v in leaves]
    flat0 = jnp.concatenate([jnp.ravel(v) for v in leaves])

    def unflat(flat):
        out, i = [], 0
        for v, n in zip(leaves, sizes):
            out.append(flat[i:i + n].reshape(np.shape(v)))
            i += n
        return jax.tree_util.tree_unflatten(treedef, out)

    rng = np.random.default_rng(8)
    fun = jax.jit(lambda flat, e, r: unflat(flat)(e, r))
    nonzero = np.zeros(flat0.shape[0], bool)
    for e, r in zip(rng.uniform(-1.5, 1.5, 4) / float(ctrl.err_gain),
                    rng.uniform(-1.5, 1.5, 4) / float(ctrl.rate_gain)):
        g = _fd_check(lambda f: fun(f, e, r), flat0)
        assert np.all(np.isfinite(g))
        nonzero |= np.abs(g) > 1e-9
    assert nonzero.sum() >= 12        # breakpoints of all three variables and the gains matter


def test_vmap_equals_loop_and_no_recompile():
    ctrl = _random_ctrl(9, "centroid")
    e, r = _inputs(13, 30, ctrl)
    loop = np.array([float(ctrl(a, b)) for a, b in zip(e, r)])
    f = jax.jit(jax.vmap(ctrl.__call__))
    np.testing.assert_allclose(np.asarray(f(e, r)), loop, rtol=0, atol=1e-13)
    step = jax.jit(lambda c, a, b: c(a, b))
    step(ctrl, 0.1, 0.2)
    n = step._cache_size()
    step(dataclasses.replace(ctrl, err_bp=ctrl.err_bp + 0.01), 0.3, -0.2)
    assert step._cache_size() == n


def test_reparameterisation_round_trip_and_order():
    rng = np.random.default_rng(10)
    for _ in range(20):
        bp = np.sort(rng.uniform(-3, 3, 5))
        np.testing.assert_allclose(F.breakpoints_from_free(F.breakpoints_to_free(bp)), bp,
                                   atol=1e-12)
        z = rng.normal(0, 5, 5)
        assert np.all(np.diff(np.asarray(F.breakpoints_from_free(z))) > 0)
    # a large gradient step in free space keeps the order
    ctrl = _random_ctrl(11)
    free = F.to_free(ctrl)
    back = F.from_free(free, ctrl)
    for a, b in zip(jax.tree_util.tree_leaves(ctrl), jax.tree_util.tree_leaves(back)):
        np.testing.assert_allclose(a, b, atol=1e-12)
    g = jax.jit(jax.grad(lambda fr: F.from_free(fr, ctrl)(0.3, -0.2)))(free)
    moved = jax.tree_util.tree_map(lambda p, d: p - 20.0 * d, free, g)
    new = F.from_free(moved, ctrl)
    for bp in (new.err_bp, new.rate_bp, new.out_bp):
        assert np.all(np.diff(np.asarray(bp)) > 0)
    assert float(new.err_gain) > 0 and float(new.out_gain) > 0


def test_make_controller_rejects_bad_input():
    with pytest.raises(QFTInputError, match="fuzzy.error_breakpoints"):
        F.make_controller(err_bp=[0, 0, 1, 2, 3])
    with pytest.raises(QFTInputError, match="fuzzy.rules"):
        F.make_controller(rules=[[3] * 5] * 5)
    with pytest.raises(QFTInputError, match="fuzzy.defuzz"):
        F.make_controller(defuzz="mom")
    with pytest.raises(QFTInputError, match="fuzzy.err_gain"):
        F.make_controller(err_gain=-1.0)
