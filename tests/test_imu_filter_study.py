"""The IMU-filter what-if study (experiments/studies/imu_filter_in_loop.py) computes the sampled
loop's margins directly from z-domain responses; without a feedback filter they must equal the
verifier's (qftjax.verify.verify_sampled), and a feedback filter of one pure sample delay must
equal the verifier's loop with one more computation-delay sample."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from experiments.studies.imu_filter_in_loop import loop_margins
from qftjax.config.problem import load_config
from qftjax.linear import kernels as K
from qftjax.linear.tf import TransferFunction
from qftjax.loop import SampledLoop
from qftjax.specs import Spec
from qftjax.verify import dense_grid, plant_coeffs_np, verify_sampled


@pytest.fixture(scope="module")
def problem():
    prob = load_config("textbook_integrator")
    tracking = Spec("tracking", upper=TransferFunction([0.0, 1.2, 12.0], [1.0, 5.0, 10.0]),
                    lower=TransferFunction([4.0], [1.0, 4.0, 4.0]), name="tracking")
    return prob, prob.specs + (tracking,)


G = TransferFunction([20.0, 40.0], [1.0, 30.0])            # lead 20 (s + 2)/(s + 30)
F = TransferFunction([10.0], [1.0, 7.0, 10.0])


def _verifier(prob, specs, loop, samples, w_n=200):
    r = verify_sampled(prob.plant, G, F, specs, samples, prob.frequencies_rad_s, w_n, None, loop,
                       step_envelope=False)
    return {s["name"]: s["worst_margin_db"] for s in r.specs}


@pytest.mark.parametrize("delay", [0, 1])
def test_margins_without_filter_equal_the_verifier(problem, delay):
    prob, specs = problem
    loop = SampledLoop(rate_hz=200.0, derivative_filter_hz=None, computation_delay_samples=delay)
    samples = prob.template_samples()
    P = plant_coeffs_np(prob.plant, samples)
    pn, pd = K.zoh(P.num, P.den, loop.dt, np)
    w = dense_grid(prob.frequencies_rad_s, 200, w_max=0.999 * loop.nyquist_rad_s)
    got = loop_margins(G, F, pn, pd, specs, loop, w)
    want = _verifier(prob, specs, loop, samples)
    assert set(got["worst_margin_db"]) == set(want)
    for k, v in want.items():
        assert got["worst_margin_db"][k] == pytest.approx(v, abs=1e-6), k
    # a unit-delay feedback filter = one more sample of computation delay
    got_h = loop_margins(G, F, pn, pd, specs, loop, w, (np.array([0.0, 1.0]), np.array([1.0, 0.0])))
    want_d = _verifier(prob, specs, replace(loop, computation_delay_samples=delay + 1), samples)
    for k in ("stability", "output_disturbance"):
        assert got_h["worst_margin_db"][k] == pytest.approx(want_d[k], abs=1e-6), k
    assert got_h["n_unstable"] == 0 and got["n_unstable"] == 0
