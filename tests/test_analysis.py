"""Verification kernels against python-control: margins, disk margins, step responses,
stability by poles and by Nyquist (with delays), and the verify() driver."""
import warnings

import control
import numpy as np
import pytest

from qftjax.verify import dense_grid, verify
from qftjax.linear.tf import TransferFunction, tf
from qftjax.linear.margins import margins, nyquist_unstable_count, stable_by_poles
from qftjax.plants import UncertainPlant
from qftjax.linear.realisation import with_derivative_filter
from qftjax.specs import Spec, Weight
from qftjax.linear.timeresp import loop_step_response, step_response
from qftjax.uncertainty import ParameterBox

W = np.logspace(-3, 4, 3000)
LOOPS = [tf([10.0], [1.0, 3.0, 3.0, 1.0]), tf([1.0, 1.0], [1.0, 0.0, 0.0]), tf([4.0, 4.0], [1.0, 2.0, 3.0, 0.0]),
         tf([0.38 * 35, 0.76 * 35, 0.38 * 35], [0.03, 1.0, 0.0, 0.0, 0.0]), tf([50.0], [1.0, 6.0, 11.0, 6.0])]


@pytest.mark.parametrize("L", LOOPS, ids=range(len(LOOPS)))
def test_margins_match_python_control(L):
    m = margins(L, W)
    gm, pm, _, wpc, wgc, _ = control.stability_margins(L.to_control())
    if np.isfinite(gm):
        assert m["gain_margin"] == pytest.approx(gm, rel=1e-6)
        assert m["phase_crossover_rad_s"] == pytest.approx(wpc, rel=1e-6)
    else:
        assert np.isinf(m["gain_margin"])
    assert m["phase_margin_deg"] == pytest.approx(pm, rel=1e-6, abs=1e-6)
    assert m["gain_crossover_rad_s"] == pytest.approx(wgc, rel=1e-6)


@pytest.mark.parametrize("L", LOOPS[:3] + LOOPS[4:], ids=range(4))
def test_disk_margins_match_python_control(L):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        dm, dgm, dpm = control.disk_margins(L.to_control(), W)
    m = margins(L, W)
    assert m["disk_margin_alpha"] == pytest.approx(dm, rel=1e-6)
    assert m["disk_phase_margin_deg"] == pytest.approx(dpm, rel=1e-6)


@pytest.mark.parametrize("T", [tf([25 / 6, 25.0], [1.0, 8.0, 25.0]), tf([100.0], [1.0, 17.0, 80.0, 100.0]),
                               tf([1.0, 2.0, 30.0], [1.0, 4.0, 12.0, 30.0])])
def test_step_response_matches_python_control(T):
    t, y = step_response(T, 4.0, 801)
    _, ref = control.step_response(T.to_control(), T=t)
    np.testing.assert_allclose(y, ref, atol=1e-10)


def test_sampled_loop_step_matches_python_control():
    dt = 0.0025
    G = tf([0.38, 0.76, 0.38], [1.0, 0.0])
    P = tf([35.0], [0.03, 1.0, 0.0, 0.0])
    Gd = with_derivative_filter(G, 20.0).c2d(dt)
    Pd = P.c2d(dt, "zoh")
    Fd = tf([3.0], [1.0, 3.0]).c2d(dt)
    t, y, _ = loop_step_response(Fd, Gd, TransferFunction(Pd.num[None], Pd.den[None], 0.0, dt), 1200, 1)
    z1 = control.tf([1.0], [1.0, 0.0], dt)
    Lc = Gd.to_control() * Pd.to_control() * z1
    ref = control.forced_response(Fd.to_control() * control.feedback(Lc, 1), T=t, U=np.ones_like(t)).outputs
    # python-control builds the closed loop from polynomials with a triple root at z = 1, which
    # costs it ~1e-5; a sample-by-sample difference-equation loop is the tight reference
    np.testing.assert_allclose(y[0], ref, atol=1e-4)
    np.testing.assert_allclose(y[0], _difference_equation_loop(Fd, Gd, Pd, 1200), atol=1e-9)


def _difference_equation_loop(Fd, Gd, Pd, n):
    """Direct-form difference equations, one sample at a time (independent of the scan code)."""
    def block(num, den):
        num, den = np.asarray(num, float), np.asarray(den, float)
        k = den.size - 1
        num = np.concatenate([np.zeros(k + 1 - num.size), num]) / den[0]
        den = den / den[0]
        xs, ys = np.zeros(k + 1), np.zeros(k + 1)

        def step(x):
            xs[1:] = xs[:-1]
            xs[0] = x
            yv = num @ xs - den[1:] @ ys[:-1]
            ys[1:] = ys[:-1]
            ys[0] = yv
            return yv
        return step
    f, g, p = block(Fd.num, Fd.den), block(Gd.num, Gd.den), block(Pd.num, Pd.den)
    out, u_prev = [], 0.0
    for k in range(n):
        yk = p(u_prev) if k > 0 else 0.0   # ZOH plant, input delayed one sample (computation)
        out.append(yk)
        u_prev = g(f(1.0) - yk)
    return np.array(out)


def test_nyquist_agrees_with_poles_and_handles_delays():
    for L in LOOPS:
        assert (nyquist_unstable_count(L, 1e3) == 0) == bool(stable_by_poles(L))
    # 0.5/(s(s+1)^2): gain margin 4 (12 dB) without delay; a delay tau destabilises when the
    # phase at the gain crossover is eaten: check against a high-order Pade approximation
    base = ([0.5], [1.0, 2.0, 1.0, 0.0])
    for tau in (0.2, 1.0, 2.5, 4.0):
        num, den = control.pade(tau, 12)
        ref = control.feedback(control.tf(*base) * control.tf(num, den), 1)
        unstable_ref = int(np.sum(np.real(ref.poles()) > 0))
        ours = nyquist_unstable_count(tf(*base, delay=tau), 1e3)
        assert ours == unstable_ref, tau


def test_nyquist_discrete_agrees_with_poles():
    P = tf([35.0], [0.03, 1.0, 0.0, 0.0]).c2d(0.0025, "zoh")
    for k in (0.1, 0.38, 3.0, 30.0):
        G = with_derivative_filter(tf([k, 2 * k, k], [1.0, 0.0]), 20.0).c2d(0.0025)
        L = G * P * tf([1.0], [1.0, 0.0], dt=0.0025)
        assert (nyquist_unstable_count(L, 1e3) == 0) == bool(stable_by_poles(L)), k


def test_derivative_filter_realisation():
    G = tf([0.38, 0.76, 0.38], [1.0, 0.0])
    Gf = with_derivative_filter(G, 20.0)
    wf = 2 * np.pi * 20
    s = 1j * W
    ref = 0.38 * (2 + 1 / s + s / (s / wf + 1))
    np.testing.assert_allclose(np.asarray(Gf.freqresp(W)), ref, rtol=1e-10)


@pytest.fixture(scope="module")
def small_problem():
    box = ParameterBox.from_dict({"k": {"nominal": 35.0, "range": [28.6, 43.5]}, "tau": {"nominal": 0.03, "range": [0.02, 0.04]}})
    plant = UncertainPlant.from_expressions(["k"], ["tau", "1", "0", "0"], box)
    specs = [Spec("stability", Weight(1.2)), Spec("output_disturbance", Weight(tf([1.5, 0.0], [1.0, 5.0]))),
             Spec("tracking", upper=tf([25 / 6, 25.0], [1.0, 8.0, 25.0]), lower=tf([100.0], [1.0, 17.0, 80.0, 100.0]))]
    return plant, specs, box.sample(4, "grid", include_nominal=True)


def test_verify_reference_hand_design(small_problem):
    plant, specs, samples = small_problem
    G, F = tf([0.38, 0.76, 0.38], [1.0, 0.0]), tf([3.0], [1.0, 3.0])
    r = verify(plant, G, F, specs, template_samples=samples, design_omegas=[0.1, 100.0], n_random=30, seed=0,
               n_freq=400, discrete={"rate_hz": 400, "derivative_filter_hz": 20})
    j = r.to_json()
    assert j["n_plants_checked"] == 17 + 30 and j["n_frequencies_checked"] >= 400
    assert j["stability"]["all_stable"] and j["stability"]["n_pole_nyquist_disagreements"] == 0
    s = {x["name"]: x for x in j["specs"]}
    # the hand design meets the continuous stability spec (max|T| ~ 1.197 < 1.2) ...
    assert s["stability"]["passed"] and 0 < s["stability"]["worst_margin_db"] < 0.1
    assert j["stability"]["max_peak_T"] == pytest.approx(1.197, abs=0.01)
    # ... and fails it in the flown 400 Hz loop with the 20 Hz derivative filter (NOTES: ~1.30)
    d = {x["name"]: x for x in j["discrete"]["specs"]}
    assert not d["stability"]["passed"] and j["discrete"]["stability"]["max_peak_T"] > 1.28
    assert j["passed"] is False
    # the reported worst margin is reproduced by a direct evaluation at the worst plant/frequency
    wp = s["stability"]["worst_plant"]["parameters"]
    Pw = tf([wp["k"]], [wp["tau"], 1.0, 0.0, 0.0])
    L = complex(np.asarray((G * Pw).freqresp(np.array([s["stability"]["worst_frequency_rad_s"]])))[0])
    assert 20 * np.log10(1.2) - 20 * np.log10(abs(L / (1 + L))) == pytest.approx(s["stability"]["worst_margin_db"], abs=1e-9)


def test_verify_flags_unstable_design(small_problem):
    plant, specs, samples = small_problem
    r = verify(plant, tf([30.0], [1.0]), tf([1.0], [1.0]), specs, template_samples=samples, design_omegas=[0.1, 100.0],
               n_random=5, seed=0, n_freq=100)
    assert not r.passed and not r.stability["all_stable"] and r.stability["n_unstable"] == r.n_plants_checked


def test_dense_grid_spans_two_decades_beyond():
    w = dense_grid([0.1, 100.0], 400)
    assert w.min() == pytest.approx(1e-3) and w.max() == pytest.approx(1e4) and w.size >= 400


def test_numpy_sampled_loop_parts_match_jax_realisation():
    """The verifier's NumPy twins (ZOH, Tustin, derivative filter) against qftjax.linear.realisation/lti."""
    from qftjax.verify import freqresp_np, plant_coeffs_np, sampled_loop_parts_np
    from qftjax.linear.realisation import sampled_loop_parts
    box = ParameterBox.from_dict({"k": {"nominal": 35.0, "range": [28.6, 43.5]}, "tau": {"nominal": 0.03, "range": [0.02, 0.04]}})
    plant = UncertainPlant.from_expressions(["k"], ["tau", "1", "0", "0"], box)
    samples = box.sample(3, "grid", include_nominal=True)
    P = plant.tf(samples)
    Pn = plant_coeffs_np(plant, samples)
    np.testing.assert_allclose(Pn.num, np.asarray(P.num), rtol=1e-14)
    np.testing.assert_allclose(Pn.den, np.asarray(P.den), rtol=1e-14)
    w = np.logspace(-1, np.log10(0.99 * np.pi * 400), 50)
    for G, fhz, pw in ((tf([0.38, 0.76, 0.38], [1.0, 0.0]), 20.0, None), (tf([2.0, 3.0], [1.0, 10.0]), None, 30.0)):
        ref = sampled_loop_parts(G, P, 400.0, fhz, pw, 1)
        got = sampled_loop_parts_np(G, Pn, 400.0, fhz, pw, 1)
        for r, g in zip(ref, got):
            np.testing.assert_allclose(freqresp_np(g, w), np.asarray(r.freqresp(w)), rtol=1e-9)


def test_expm_np_matches_scipy():
    import scipy.linalg
    from qftjax.linear.timeresp import expm_np
    rng = np.random.default_rng(3)
    for scale in (1e-3, 0.2, 5.0, 60.0):
        M = scale * rng.standard_normal((7, 4, 4))
        ref = np.stack([scipy.linalg.expm(m) for m in M])
        np.testing.assert_allclose(expm_np(M), ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
