"""Tuner pieces against independent references, and end-to-end tuning (slow) on the paper problem."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qftjax.bounds import compute_bounds, loop_margins_db, phase_grid
from qftjax.errors import QFTInputError
from qftjax.linear.tf import TransferFunction as TF
from qftjax.plants import UncertainPlant
from qftjax.linear.kernels import zoh_freqresp
from qftjax.linear.realisation import sampled_loop_parts
from qftjax.loop import SampledLoop
from qftjax.specs import Spec, Weight
from qftjax.templates import compute_template
from qftjax.uncertainty import ParameterBox
from optimize.constraints import bound_margins_db
from optimize.loop import closed_loop_poly, realised_coefficients, realised_freqresp, stability_margin
from optimize.structures import PAPER_CONTROLLER, Structure

W = [0.1, 0.5, 1, 2, 5, 10, 20, 50, 100]


@pytest.fixture(scope="module")
def paper():
    box = ParameterBox.from_dict({"k": {"nominal": 34.5, "range": [28.6, 43.5]},
                                  "tau": {"nominal": 0.03, "range": [0.02, 0.04]}})
    plant = UncertainPlant.from_expressions(["k"], ["tau", "1", "0", "0"], box)
    specs = [Spec("stability", Weight(1.2)), Spec("output_disturbance", Weight(TF([1.5, 0], [1, 5]))),
             Spec("tracking", upper=TF([25 / 6, 25], [1, 8, 25]), lower=TF([100.0], np.poly([-2, -5, -10])),
                  freq_range_rad_s=(0.0, 100.0))]
    return plant, specs


@pytest.mark.parametrize("mode", ["derivative", "error"])
def test_realised_discrete_controller_matches_tustin_of_filtered(mode):
    d = SampledLoop(400.0, 20.0, mode, 1)
    th = PAPER_CONTROLLER.from_roots(0.38, [1.0, 2.0])
    w = np.logspace(-1, np.log10(0.99 * np.pi * 400), 60)
    num, den = (np.asarray(c) for c in realised_coefficients(PAPER_CONTROLLER, th, d))
    Gd = TF(num, den).c2d(d.dt, "tustin")
    np.testing.assert_allclose(np.asarray(realised_freqresp(PAPER_CONTROLLER, th, w, d)), np.asarray(Gd.freqresp(w)), rtol=1e-8)
    # the verifier's realisation of the same loop (both modes)
    from qftjax.linear.freqresp import freqresp_np
    G = PAPER_CONTROLLER.to_tf(th)
    P = TF([35.0], [0.03, 1, 0, 0])
    Gd_ref, _, _ = sampled_loop_parts(TF(np.asarray(G.num), np.asarray(G.den)), P, d)
    np.testing.assert_allclose(np.asarray(realised_freqresp(PAPER_CONTROLLER, th, w, d)),
                               freqresp_np(Gd_ref, w), rtol=1e-8)


def test_zoh_response_matches_c2d():
    num = np.array([[35.0], [30.0]])
    den = np.array([[0.03, 1, 0, 0], [0.02, 1, 0.5, 0]])
    w = np.logspace(-1, 3, 25)
    ref = np.asarray(TF(num, den).c2d(1 / 400, "zoh").freqresp(w)) * np.exp(-1j * w / 400)
    for got in (zoh_freqresp(num, den, w, 1 / 400, 1, np), np.asarray(zoh_freqresp(jnp.asarray(num), jnp.asarray(den), w, 1 / 400, 1))):
        np.testing.assert_allclose(got, ref, rtol=1e-6)


def test_bound_margins_match_qft_core(paper):
    plant, specs = paper
    tpl = compute_template(plant, plant.box.sample(4, "grid", include_nominal=True), W)
    b = compute_bounds(tpl, specs, phase_grid(2.0))
    arrs = tuple(jnp.asarray(a) for a in (b.lo_db, b.hi_db, b.band_lo_db, b.band_hi_db))
    L0 = np.asarray(PAPER_CONTROLLER.freqresp(PAPER_CONTROLLER.from_roots(0.38, [1.0, 1.0]), np.asarray(W))) * tpl.nominal
    ref = np.asarray(loop_margins_db(arrs, b.phases_deg, jnp.asarray(L0)))
    got = np.asarray(jax.jit(lambda x: bound_margins_db(arrs, (-360.0, 0.0, 181), x))(jnp.asarray(L0)))
    np.testing.assert_allclose(got, ref, atol=1e-9)


def test_stability_margin_sign():
    th = PAPER_CONTROLLER.from_roots(0.38, [1.0, 1.0])
    nP, dP = jnp.array([35.0]), jnp.array([0.03, 1.0, 0.0, 0.0])
    assert float(stability_margin(closed_loop_poly(PAPER_CONTROLLER, th, nP, dP, None), False)) > 0
    bad = PAPER_CONTROLLER.from_roots(0.38, [30.0, 30.0])  # zeros far above crossover: unstable
    roots = np.roots(np.asarray(closed_loop_poly(PAPER_CONTROLLER, bad, nP, dP, None)))
    m = float(stability_margin(closed_loop_poly(PAPER_CONTROLLER, bad, nP, dP, None), False))
    assert (m > 0) == bool(np.all(roots.real < 0))


@pytest.mark.slow
def test_paper_problem_verified_below_hand_design():
    """The shipped paper study (its [design.tune]: the 400 Hz loop, biproper prefilter, zeros
    above 0.5 rad/s, the verifier's 400-point grid) is tuned, verified in the continuous and the
    sampled loop, and needs less HF gain than the hand design 0.38 (s+1)^2/s."""
    from optimize.qft_tuner import options_from_config, tune
    from sims.study import load_study
    cfg = load_study("paper").problem
    structure, opts = options_from_config(cfg, cfg.tune)
    res = tune(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, structure, opts, progress=False,
               reference=(cfg.controller, cfg.prefilter))
    assert res.passed and res.verification["passed"] and res.verification["discrete"]["passed"], res.diagnosis
    assert res.hf_gain < 0.38
    assert len(res.best_per_start) == opts.n_starts


def test_infeasible_structure_is_diagnosed(paper):
    """A pure integral controller K/s cannot stabilise k/(s^2(tau s+1)): the tuner must say the
    problem looks infeasible, name blocking constraints with frequencies, and claim nothing."""
    from optimize.qft_tuner import TuneOptions, tune
    from optimize.solver import SolverOptions
    plant, specs = paper
    opts = TuneOptions(n_starts=64, max_rounds=1, n_sobol=0, n_dense=40, prefilter=None,
                       solver=SolverOptions(n_outer=2, n_inner=15, lbfgs_steps=3))
    res = tune(plant, specs[:2], W, Structure(1, 0, 0), opts, progress=False)
    # every bound is non-empty (a PID meets them): not a proof, so not "infeasible"
    assert res.status == "no_feasible_design_found" and not res.passed and res.verification is None
    assert res.proof == [] and "not a proof" in res.advice and "best margin reached" in res.advice
    assert res.diagnosis and all(d["margin_db"] < 0 for d in res.diagnosis)
    assert any(d["frequency_rad_s"] is not None for d in res.diagnosis)
    assert res.to_json()["passed"] is False


def test_proven_infeasible_specs_are_reported_with_the_proof(paper):
    """|T| <= 0.5 and |S| <= 0.1 cannot both hold (|S| + |T| >= |S + T| = 1): every composite
    bound is empty at every phase, which the tuner reports as the proof of "infeasible"."""
    from optimize.qft_tuner import TuneOptions, tune
    from optimize.solver import SolverOptions
    plant, _ = paper
    specs = [Spec("stability", Weight(0.5)), Spec("output_disturbance", Weight(0.1))]
    opts = TuneOptions(n_starts=8, max_rounds=1, n_sobol=0, n_dense=40, prefilter=None,
                       solver=SolverOptions(n_outer=1, n_inner=5, lbfgs_steps=2))
    res = tune(plant, specs, W, PAPER_CONTROLLER, opts, progress=False)
    assert res.status == "infeasible" and not res.passed
    assert res.proof and {e["omega_rad_s"] for e in res.proof} == set(map(float, W))
    assert all(e["all_phases_empty"] for e in res.proof) and "proven infeasible" in res.advice
    assert res.to_json()["infeasibility_proof"] == res.proof


def test_search_box_follows_the_plant_gain(paper):
    """The gain box moves with the plant: 1e-3 of the plant gain shifts it up by ln(1e3), and the
    hard ±12 box no longer caps the gain (e^12 ≈ 1.6e5)."""
    from optimize.structures import search_box
    plant, _ = paper
    P0 = plant.nominal()
    b1 = search_box(PAPER_CONTROLLER, P0, W)
    b2 = search_box(PAPER_CONTROLLER, TF(np.asarray(P0.num) * 1e-3, np.asarray(P0.den)), W)
    np.testing.assert_allclose(np.subtract(b2["log_gain_range"], b1["log_gain_range"]), np.log(1e3), rtol=1e-12)
    lo, hi = PAPER_CONTROLLER.bounds(0.5, **b2)
    assert hi[0] > 12.0 and lo[1] == np.log(0.5) and hi[1] == b2["log_frequency_range"][1]
    # the paper's hand gain 0.38 lies well inside the paper's box
    assert b1["log_gain_range"][0] + 5 < np.log(0.38) < b1["log_gain_range"][1] - 5


def test_root_cap_bounds_the_controller_roots(paper):
    """max_root_multiple caps every controller root frequency at that multiple of the highest
    design frequency (the gain and the prefilter's roots are not capped); a bad value is refused
    naming the key."""
    from optimize.qft_tuner import TuneOptions, tuner_box
    plant, _ = paper
    fm = PAPER_CONTROLLER.frequency_mask()
    lo, hi = tuner_box(PAPER_CONTROLLER, None, plant.nominal(), W, TuneOptions(max_root_multiple=10.0))
    np.testing.assert_allclose(hi[fm], np.log(10.0 * max(W)), rtol=1e-12)
    lo2, hi2 = tuner_box(PAPER_CONTROLLER, None, plant.nominal(), W, TuneOptions(max_root_multiple=None))
    assert np.all(hi2[fm] > hi[fm] + 10) and hi2[0] == hi[0] and np.array_equal(lo, lo2)
    for bad in (0.5, float("inf"), True, "10"):
        with pytest.raises(QFTInputError, match="max_root_multiple"):
            TuneOptions.from_dict({"max_root_multiple": bad})


def test_numpy_effective_plant_matches_jax_zoh_response(paper):
    """The tuner's NumPy effective (ZOH + delay) plant against the JAX solve-based ZOH response
    (itself tested against c2d above; expm vs scipy in tests/test_kernels.py)."""
    from optimize.loop import effective_plant, plant_coeffs
    plant, _ = paper
    samples = plant.box.sample(3, "grid", include_nominal=True)
    d = SampledLoop(400.0, 20.0, computation_delay_samples=1)
    w = np.logspace(-2, np.log10(0.99 * np.pi * 400), 40)
    num, den, _ = plant_coeffs(plant, samples)
    ref = np.asarray(zoh_freqresp(num, den, w, d.dt, 1))
    # the NumPy path goes through the discrete TF (as the verifier does): evaluating its
    # polynomials next to the double root at z = 1 costs ~1e-6 relative at 0.01 rad/s (~1e-5 dB)
    np.testing.assert_allclose(effective_plant(plant, samples, w, d), ref, rtol=1e-5)
    np.testing.assert_allclose(effective_plant(plant, samples, w, None), np.asarray(plant.freqresp(samples, w)), rtol=1e-12)


def test_solver_compiles_once_across_calls(paper):
    """JAX contract: the solver's value-and-grad compiles once; a second solve on new data of the
    same shapes (another round / sweep variant) does not recompile."""
    from optimize.constraints import build_problem, constraint_fn
    from optimize.seeding import classical_seeds
    from optimize.solver import SolverOptions, make_solver
    from qftjax.uncertainty import pad_samples
    plant, specs = paper
    S = PAPER_CONTROLLER
    opts = SolverOptions(n_outer=1, n_inner=3, lbfgs_steps=2, n_feasibility=2)
    solve, evaluate = make_solver(lambda th: 20 * jnp.log10(S.hf_gain(th)), constraint_fn(S, None), opts)
    seeds = classical_seeds(S, plant.nominal(), W, 8, 0)
    for k, n in enumerate((3, 4)):
        samples = pad_samples(plant.box.sample(n, "grid", include_nominal=True), 32)
        prob = build_problem(S, plant, specs[:2], samples, W, None, 30)
        with jax.log_compiles():
            import logging
            records = []
            h = logging.Handler()
            h.emit = lambda r: records.append(r.getMessage())
            lg = logging.getLogger("jax._src.interpreters.pxla")
            lg.addHandler(h)
            try:
                solve(seeds, prob.data, required=prob.required)
            finally:
                lg.removeHandler(h)
        lagr_compiles = [m for m in records if "Compiling" in m and "lagr" in m]
        assert len(lagr_compiles) == (1 if k == 0 else 0), lagr_compiles


@pytest.mark.slow
def test_plant_with_1e_3_gain_gets_a_1e3_times_larger_verified_controller(paper):
    """No hard-coded box: 1e-3 of the paper plant's gain is tuned and verified, with the HF gain
    1e3 times the unscaled problem's (the loop L = C·P is the same problem)."""
    from optimize.qft_tuner import TuneOptions, tune
    plant, specs = paper
    box = ParameterBox.from_dict({"k": {"nominal": 34.5e-3, "range": [28.6e-3, 43.5e-3]},
                                  "tau": {"nominal": 0.03, "range": [0.02, 0.04]}})
    small = UncertainPlant.from_expressions(["k"], ["tau", "1", "0", "0"], box)
    opts = TuneOptions(n_starts=32, max_rounds=2, prefilter=None, n_verify_random=200)
    r1 = tune(plant, specs[:2], W, PAPER_CONTROLLER, opts, progress=False)
    r2 = tune(small, specs[:2], W, PAPER_CONTROLLER, opts, progress=False)
    assert r1.passed and r2.passed and r2.status == "verified"
    assert 0.9e3 < r2.hf_gain / r1.hf_gain < 1.1e3


@pytest.fixture(scope="module")
def integrator_runs():
    """textbook_integrator tuned with the tighten stage off and on (shipped options)."""
    import dataclasses

    from optimize.qft_tuner import options_from_config, tune
    from sims.study import load_study
    cfg = load_study("textbook_integrator").problem
    structure, opts = options_from_config(cfg)

    def run(o):
        return tune(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, structure, o, progress=False,
                    reference=(cfg.controller, cfg.prefilter))
    return cfg, opts, run, run(dataclasses.replace(opts, tighten_margin_db=None)), run(opts)


def test_tighten_stage_keeps_a_lower_design_only_when_it_verifies(integrator_runs):
    """The last stage (qft_tuner.tighten) re-polishes the verified winner to tighten_margin_db:
    the kept design has a lower k_hf, passes the tuner's verifier and a fresh verification on
    2000 other random plants (qftjax.verify, itself checked against python-control), and its
    record names every attempt."""
    from qftjax.verify import verify
    cfg, opts, _, off, on = integrator_runs
    assert off.passed and off.tightened is None
    t = on.tightened
    assert on.passed and t["accepted"] and t["start_hf_gain"] == pytest.approx(off.hf_gain, rel=1e-12)
    assert on.hf_gain < off.hf_gain * (1 - 1e-3) and t["hf_gain"] == on.hf_gain
    assert 1 <= len(t["attempts"]) <= 3 and all(a["margin_db"] >= opts.tighten_margin_db for a in t["attempts"])
    fresh = verify(cfg.plant, on.controller, on.prefilter, list(cfg.specs), template_samples=on.samples,
                   design_omegas=cfg.frequencies_rad_s, n_random=2000, seed=12345, loop=opts.discrete)
    assert fresh.passed


def test_tighten_stage_restores_the_design_when_no_attempt_verifies(integrator_runs, monkeypatch):
    """Every attempt refused by the verifier: the result is the solve's verified winner, with
    its plant set, and the record says so."""
    import optimize.qft_tuner as qt
    cfg, opts, run, off, _ = integrator_runs
    real = qt._verify_design
    calls = []

    def refusing(S, st, C, bad, rec):
        out = real(S, st, C, bad, rec)
        calls.append(1)
        if "margin_db" in rec:          # an attempt of the tighten stage (a round record has none)
            st.ver = dict(st.ver, passed=False)
        return out
    monkeypatch.setattr(qt, "_verify_design", refusing)
    res = run(opts)
    assert res.passed and res.tightened is not None and not res.tightened["accepted"]
    assert res.hf_gain == pytest.approx(off.hf_gain, rel=1e-12)
    assert {k: np.asarray(v).tolist() for k, v in res.samples.items()} == \
        {k: np.asarray(v).tolist() for k, v in off.samples.items()}
    assert len(res.tightened["attempts"]) <= qt.TIGHTEN_TRIES


def test_tighten_margin_is_validated():
    from optimize.qft_tuner import TuneOptions
    assert TuneOptions.from_dict({"tighten_margin_db": False}).tighten_margin_db is None
    assert TuneOptions.from_dict({"tighten_margin_db": 0.02}).tighten_margin_db == 0.02
    for bad in (-0.1, 7.0, True, "0.02", float("nan")):
        with pytest.raises(QFTInputError, match="tighten_margin_db"):
            TuneOptions.from_dict({"tighten_margin_db": bad})
