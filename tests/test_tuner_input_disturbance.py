"""Regression: the tuner must not call a feasible problem infeasible. The paper problem with an
input-disturbance spec W_i = 2.0 (continuous loop), which the hand design 0.38(s+1)^2/s meets,
must come back verified, checked again here by an independent verifier run on fresh plants."""
import numpy as np
import pytest

from qftjax.verify import verify
from sims.study import load_study
from optimize.qft_tuner import options_from_config, tune


@pytest.mark.slow
def test_paper_with_input_disturbance_is_tuned_and_verified():
    cfg = load_study("paper_input_disturbance").problem
    specs = list(cfg.specs)
    assert any(s.kind == "input_disturbance" for s in specs)
    # the hand design meets every frequency-domain spec of this problem (so it is feasible)
    hand = verify(cfg.plant, cfg.controller, cfg.prefilter, specs, template_samples=cfg.template_samples(),
                  design_omegas=cfg.frequencies_rad_s, n_random=200, seed=3).to_json()
    assert all(s["passed"] for s in hand["specs"] if s["type"] != "tracking")
    structure, opts = options_from_config(cfg, {**cfg.tune, "n_verify_random": 200})
    res = tune(cfg.plant, specs, cfg.frequencies_rad_s, structure, opts, progress=False,
               reference=(cfg.controller, cfg.prefilter))
    assert res.status == "verified" and res.passed, res.diagnosis
    assert len(res.best_per_start) == opts.n_starts
    assert res.hf_gain < 0.38
    # the whole-box screen (n_screen_global) finds the basin with a zero far below the band: 0.2752
    # (without it 0.3597; global bracket's certified lower end 0.2691)
    assert res.hf_gain < 0.28
    # independent check on plants the tuner never saw (other seed, more plants)
    again = verify(cfg.plant, res.controller, res.prefilter, specs, template_samples=cfg.template_samples(),
                   design_omegas=cfg.frequencies_rad_s, n_random=500, seed=11).to_json()
    assert again["passed"]
    idm = [s for s in again["specs"] if s["type"] == "input_disturbance"][0]
    assert idm["worst_margin_db"] >= 0.0
    np.testing.assert_allclose(res.hf_gain, float(np.asarray(res.controller.hf_gain())), rtol=1e-12)
