"""Sobol screening and SLSQP polish of the QFT tuner, against brute force and analytic optima."""
import jax.numpy as jnp
import numpy as np
import pytest

import qftjax

qftjax.enable_x64()


@pytest.fixture(scope="module")
def integrator_problem():
    """The textbook integrator config's round-1 problem (continuous loop, no prefilter)."""
    from qftjax.config import load_config
    from optimize.constraints import build_problem
    from optimize.qft_tuner import options_from_config, template_samples
    from qftjax.configs import __file__ as cfg_dir
    import os
    cfg = load_config(os.path.join(os.path.dirname(cfg_dir), "textbook_integrator.toml"))
    structure, opts = options_from_config(cfg)
    samples = template_samples(cfg.plant, 4, 0)
    problem = build_problem(structure, cfg.plant, list(cfg.specs), samples, cfg.frequencies_rad_s, None, 60)
    return structure, problem


def _brute(structure, problem, margin):
    """jit(vmap over gains (dB) of: every bound met by ``margin`` and nominal loop stable), for a shape."""
    import jax
    from optimize.constraints import bound_margins_db
    from optimize.loop import closed_loop_poly, realised_freqresp, stability_margin

    def ok(g, shape):
        theta = jnp.concatenate([jnp.atleast_1d(g * jnp.log(10.0) / 20.0), shape])
        good = True
        for lp in problem.data:
            L0 = realised_freqresp(structure, theta, lp.w_design, lp.disc) * lp.Pe0_design
            m = bound_margins_db(lp.bounds, lp.phase_span, L0)
            stab = stability_margin(closed_loop_poly(structure, theta, lp.nP, lp.dP, lp.disc), lp.disc is not None)
            good = good & (jnp.min(m) >= margin - 1e-7) & (stab > 0)
        return good
    return jax.jit(jax.vmap(ok, in_axes=(0, None)))


def test_min_bound_gain_matches_brute_force(integrator_problem):
    """The least gain meeting every bound (and nominal stability) equals a fine log-gain scan."""
    import jax
    from optimize.screening import min_bound_gain_db
    structure, problem = integrator_problem
    fn = jax.jit(min_bound_gain_db(structure, problem.data, 0.05))
    brute = _brute(structure, problem, 0.05)
    rng = np.random.default_rng(3)
    grid = np.linspace(-100.0, 150.0, 10001)          # dB, 0.025 dB steps
    checked = 0
    for _ in range(8):
        shape = np.array([rng.uniform(-1.5, 2.5), rng.uniform(1.0, 5.0)])   # log z, log p
        x, ok = (float(a) for a in fn(jnp.asarray(np.r_[0.0, shape]), problem.data))
        feas = np.asarray(brute(jnp.asarray(grid), jnp.asarray(shape)))
        if not feas.any():
            assert not ok
            continue
        first = grid[np.argmax(feas)]
        checked += 1
        assert ok
        assert x <= first + 1e-9, (x, first)                 # never above the least feasible gain on the grid
        assert x >= first - 0.025 - 1e-9, (x, first)         # and not below it by more than a step
        assert bool(brute(jnp.asarray([x + 1e-6]), jnp.asarray(shape))[0])
    assert checked >= 4


def test_select_orders_and_thins():
    from optimize.screening import select
    th = np.array([[0.0, 0.0], [0.05, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])
    f = np.array([1.0, 0.5, 2.0, 0.1, 9.0])
    c = np.array([0.1, 0.2, 0.3, -1.0, -0.5])
    idx = select(th, f, c, keep=4, min_distance=0.1)
    # feasible by objective (1 before 0; 0 is within 0.1 of 1 and dropped), then infeasible by margin
    assert idx.tolist() == [1, 2, 4, 3]


def test_canonical_order_sorts_real_roots():
    from optimize.screening import canonical_order
    from optimize.structures import Structure
    s = Structure(n_integrators=1, n_real_zeros=2, n_real_poles=2)
    th = np.array([[0.3, 2.0, 1.0, 5.0, 4.0]])
    assert canonical_order(s, th).tolist() == [[0.3, 1.0, 2.0, 4.0, 5.0]]


def test_polish_reaches_the_analytic_optimum():
    """min θ0 s.t. c1 = θ0 - 1 - (θ1 - 0.3)² >= the 0.05 margin, θ1 <= 2, and an entry with a
    reduced requirement that starts at 1e-8 (as the tracking band near DC): the optimum (1.05, 0.3)."""
    from optimize.polish import polish

    def objective(th):
        return th[0]

    def constraints(th, data):
        return jnp.stack([th[0] - 1.0 - (th[1] - 0.3) ** 2, 2.0 - th[1], data * jnp.ones(())])
    th, f, c, recs = polish(objective, constraints, ("toy",), np.array([[3.0, 1.5]]), jnp.asarray(1e-8),
                            np.array([0.01, 0.01, 0.0]), (np.array([-5.0, -5.0]), np.array([5.0, 5.0])),
                            margin_db=0.05, gain_index=None)
    assert recs[0]["accepted"]
    np.testing.assert_allclose(th[0], [1.05, 0.3], atol=2e-4)
    assert c[0] >= 0 and abs(f[0] - 1.05) < 2e-4


def test_polish_restores_feasibility_of_an_infeasible_start():
    from optimize.polish import polish

    def constraints(th, data):
        return jnp.stack([th[0] - 1.0])
    th, f, c, recs = polish(lambda t: t[0], constraints, ("toy1",), np.array([[-3.0]]), None, np.zeros(1),
                            (np.array([-5.0]), np.array([5.0])), gain_index=None)
    # the start is infeasible; the polish must reach feasibility at the optimum 1 + 0.05 (the margin)
    assert c[0] >= 0 and abs(th[0, 0] - 1.05) < 1e-5


def test_advice_names_a_verifier_failure_without_a_margin():
    """A stability failure of the verifier has no margin: the advice still says where (was a TypeError)."""
    from optimize.qft_tuner import _advice
    diag = [{"loop": "sampled 400 Hz", "constraint": "verifier", "spec": "stability (closed-loop poles)",
             "frequency_rad_s": None, "margin_db": None}]
    msg = _advice("not_verified", diag, [])
    assert "failed the classical verifier" in msg and "stability (closed-loop poles)" in msg
    msg = _advice("not_verified", diag + [{"loop": "continuous", "constraint": "verifier", "spec": "stability",
                                           "frequency_rad_s": 2.0, "margin_db": -0.01}], [])
    assert "-0.01 dB" in msg and "2 rad/s" in msg
