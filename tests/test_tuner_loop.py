"""Regression: the tuner verifies exactly the sampled loop it tuned (``TuneOptions.discrete``, a
:class:`qftjax.loop.SampledLoop`). The old ``Discretisation.to_verify()`` dropped the computation
delay and the filter mode, so the verifier always checked a one-sample delay."""
import numpy as np
import pytest

from qftjax.linear.tf import TransferFunction as TF
from qftjax.loop import SampledLoop
from qftjax.plants import UncertainPlant
from qftjax.specs import Spec, Weight
from qftjax.uncertainty import ParameterBox

W = [0.1, 0.5, 1, 2, 5, 10, 20, 50, 100]


@pytest.mark.parametrize("loop", [SampledLoop(400.0, 20.0, "derivative", 2), SampledLoop(400.0, 20.0, "error", 1)],
                         ids=["delay2", "error_mode"])
def test_tuner_verifies_its_own_loop(loop, monkeypatch):
    import optimize.qft_tuner as qt
    from optimize.solver import SolverOptions
    from optimize.structures import PAPER_CONTROLLER
    box = ParameterBox.from_dict({"k": {"nominal": 34.5, "range": [28.6, 43.5]},
                                  "tau": {"nominal": 0.03, "range": [0.02, 0.04]}})
    plant = UncertainPlant.from_expressions(["k"], ["tau", "1", "0", "0"], box)
    specs = [Spec("stability", Weight(1.2)), Spec("output_disturbance", Weight(TF([1.5, 0], [1, 5])))]
    seen = []
    real_verify = qt.verify

    def recording_verify(*a, **kw):
        seen.append(kw.get("loop"))
        return real_verify(*a, **kw)
    monkeypatch.setattr(qt, "verify", recording_verify)
    opts = qt.TuneOptions(n_starts=8, seed=0, max_rounds=1, n_sobol=0, n_dense=40, prefilter=None,
                          n_verify_random=20, worst_case_random=16, discrete=loop,
                          solver=SolverOptions(n_outer=2, n_inner=10, lbfgs_steps=3))
    res = qt.tune(plant, specs, W, PAPER_CONTROLLER, opts, progress=False)
    # the search is deterministic (seed 0): this problem gives feasible starts in round 1 (6 of 8
    # for both loops), so the round's design is always verified: an infeasible solve is a failure
    assert res.rounds[0]["n_feasible_starts"] >= 1 and res.status in ("verified", "not_verified"), res.status
    # round 1's verification, then any of the tighten stage's (qft_tuner.tighten): all of this loop
    assert seen and all(s is loop for s in seen), seen
    d = res.verification["discrete"]
    assert {k: d[k] for k in loop.to_json()} == loop.to_json()
    assert np.isfinite(d["stability"]["max_peak_T"])
