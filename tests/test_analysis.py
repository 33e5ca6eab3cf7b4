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
from qftjax.errors import QFTInputError
from qftjax.linear.realisation import with_derivative_filter
from qftjax.loop import SampledLoop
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
    # with the Nyquist cross-check (off by default: rational loops are decided by their poles),
    # so the pole and Nyquist verdicts can be compared
    r = verify(plant, G, F, specs, template_samples=samples, design_omegas=[0.1, 100.0], n_random=30, seed=0,
               n_freq=400, loop=SampledLoop(400.0, 20.0), nyquist_cross_check=True)
    j = r.to_json()
    assert j["n_plants_checked"] == 17 + 30 and j["n_frequencies_checked"] >= 400
    assert j["stability"]["all_stable"] and j["stability"]["n_pole_nyquist_disagreements"] == 0
    assert j["stability"]["method"] == j["discrete"]["stability"]["method"] == "nyquist+poles"
    assert j["discrete"]["stability"]["n_pole_nyquist_disagreements"] == 0
    s = {x["name"]: x for x in j["specs"]}
    d = {x["name"]: x for x in j["discrete"]["specs"]}
    peak_c, peak_d = _reference_peaks_T(plant, samples, 30, 0)
    # the hand design meets the continuous stability spec (max|T| just below 1.2) ...
    assert peak_c < 1.2 and s["stability"]["passed"]
    assert j["stability"]["max_peak_T"] == pytest.approx(peak_c, rel=1e-4)
    assert j["stability"]["max_peak_T"] <= peak_c * (1 + 1e-6)        # a grid maximum: not above the peak
    assert s["stability"]["worst_margin_db"] == pytest.approx(20 * np.log10(1.2 / peak_c), abs=2e-3)
    # ... and fails it in the flown 400 Hz loop with the 20 Hz derivative filter
    # (sims/configs/reconstruction.md)
    assert peak_d > 1.2 and not d["stability"]["passed"]
    assert j["discrete"]["stability"]["max_peak_T"] == pytest.approx(peak_d, rel=1e-3)
    assert j["discrete"]["stability"]["max_peak_T"] <= peak_d * (1 + 1e-6)
    assert d["stability"]["worst_margin_db"] == pytest.approx(20 * np.log10(1.2 / peak_d), abs=1e-2)
    assert j["passed"] is False
    # the reported worst margin is reproduced by a direct evaluation at the worst plant/frequency
    wp = s["stability"]["worst_plant"]["parameters"]
    Pw = tf([wp["k"]], [wp["tau"], 1.0, 0.0, 0.0])
    L = complex(np.asarray((G * Pw).freqresp(np.array([s["stability"]["worst_frequency_rad_s"]])))[0])
    assert 20 * np.log10(1.2) - 20 * np.log10(abs(L / (1 + L))) == pytest.approx(s["stability"]["worst_margin_db"], abs=1e-9)


def _reference_peaks_T(plant, samples, n_random, seed):
    """max |T| = |L/(1 + L)| of the hand design 0.38 (s + 1)^2 / s over the verifier's plants
    (template plus its random draws), with python-control on dense grids: the continuous loop,
    and the flown 400 Hz loop (derivative part through the 20 Hz low-pass, Tustin; ZOH plant;
    one sample of computation delay)."""
    from qftjax.verify import verification_samples
    dt, wf = 1 / 400, 2 * np.pi * 20.0
    C = control.tf([0.38, 0.76, 0.38], [1.0, 0.0])
    Cf = control.tf([0.76], [1.0]) + control.tf([0.38], [1.0, 0.0]) + control.tf([0.38 * wf, 0.0], [1.0, wf])
    Cd = control.sample_system(Cf, dt, "tustin")
    delay = control.tf([1.0], [1.0, 0.0], dt)
    w = np.logspace(-3, 4, 20000)
    zd = np.exp(1j * np.logspace(-3, np.log10(0.999 * np.pi / dt), 20000) * dt)
    peak_c = peak_d = 0.0
    allp = verification_samples(plant, samples, n_random, seed)
    for k, tau in zip(allp["k"], allp["tau"]):
        P = control.tf([k], [tau, 1.0, 0.0, 0.0])
        peak_c = max(peak_c, np.abs(control.feedback(C * P, 1)(1j * w)).max())
        L = Cd * control.sample_system(P, dt, "zoh") * delay
        peak_d = max(peak_d, np.abs(control.feedback(L, 1)(zd)).max())
    return float(peak_c), float(peak_d)


def test_verify_flags_unstable_design(small_problem):
    plant, specs, samples = small_problem
    r = verify(plant, tf([30.0], [1.0]), tf([1.0], [1.0]), specs, template_samples=samples, design_omegas=[0.1, 100.0],
               n_random=5, seed=0, n_freq=100)
    assert not r.passed and not r.stability["all_stable"] and r.stability["n_unstable"] == r.n_plants_checked


def test_dense_grid_spans_two_decades_beyond():
    w = dense_grid([0.1, 100.0], 400)
    assert w.min() == pytest.approx(1e-3) and w.max() == pytest.approx(1e4) and w.size >= 400


def test_sampled_loop_parts_match_scipy():
    """The flown loop's parts (qftjax.linear.realisation) against scipy: ZOH plant
    (cont2discrete), Tustin (bilinear, prewarped) of the filtered controller in both modes."""
    import scipy.signal
    from qftjax.linear.freqresp import freqresp_np
    from qftjax.linear.margins import NpTF
    from qftjax.linear.realisation import sampled_controller, sampled_loop_parts
    G, F = tf([0.38, 0.76, 0.38], [1.0, 0.0]), tf([3.0], [1.0, 3.0])
    P = NpTF(np.array([[35.0], [30.0]]), np.array([[0.03, 1.0, 0.0, 0.0], [0.02, 1.0, 0.0, 0.0]]), np.zeros(2), None)
    w = np.logspace(-1, np.log10(0.99 * np.pi * 400), 50)
    wf = 2 * np.pi * 20.0
    # C = Kp + Ki/s + Kd·s·F (derivative mode) or IC·F (error mode), F = wf/(s + wf), over s(s + wf)
    refs = {"derivative": (np.polyadd(np.polymul([0.76, 0.38], [1.0, wf]), [0.38 * wf, 0.0, 0.0]), [1.0, wf, 0.0]),
            "error": (np.array([0.38, 0.76, 0.38]) * wf, [1.0, wf, 0.0])}
    for mode, pw in (("derivative", None), ("error", 30.0), ("derivative", 50.0)):
        loop = SampledLoop(400.0, 20.0, mode, 2, pw)
        Gd, Pd, dly = sampled_loop_parts(G, P, loop)
        fs = 400.0 if pw is None else pw / np.tan(pw / 800.0) / 2
        nr, dr = scipy.signal.bilinear(*refs[mode], fs)
        _, h = scipy.signal.freqz(nr, dr, worN=w / 400.0)
        np.testing.assert_allclose(freqresp_np(Gd, w), h, rtol=1e-9)
        _, Fd = sampled_controller(G, loop, F)     # the prefilter through the same (prewarped) map
        fr, fdr = scipy.signal.bilinear([3.0], [1.0, 3.0], fs)
        np.testing.assert_allclose(freqresp_np(Fd, w), scipy.signal.freqz(fr, fdr, worN=w / 400.0)[1], rtol=1e-10)
        nz, dz, _ = scipy.signal.cont2discrete(([35.0], [0.03, 1.0, 0.0, 0.0]), 1 / 400.0, "zoh")
        np.testing.assert_allclose(Pd.den[0], dz, rtol=1e-10)
        np.testing.assert_allclose(np.trim_zeros(Pd.num[0], "f"), np.trim_zeros(np.ravel(nz), "f"), rtol=1e-8)
        assert float(dly.delay) == pytest.approx(2 / 400.0)


def test_verify_honours_every_loop_field(small_problem):
    """verify(loop=...) checks exactly the loop given: the JSON reports its fields, the
    computation delay and the filter mode change the sampled result, a 3-sample delay fails."""
    plant, specs, samples = small_problem
    G, F = tf([0.3, 0.6, 0.3], [1.0, 0.0]), tf([3.0], [1.0, 3.0])
    kw = dict(template_samples=samples, design_omegas=[0.1, 100.0], n_random=10, seed=0, n_freq=200)
    peaks = {}
    for loop in (SampledLoop(400.0, 20.0, "derivative", 0), SampledLoop(400.0, 20.0, "derivative", 3),
                 SampledLoop(400.0, 20.0, "error", 0), SampledLoop(400.0, 20.0, "derivative", 0, 30.0)):
        j = verify(plant, G, F, specs, loop=loop, **kw).to_json()["discrete"]
        assert {k: j[k] for k in loop.to_json()} == loop.to_json()
        peaks[loop] = j["stability"]["max_peak_T"]
        if loop.computation_delay_samples == 3:
            assert not j["passed"] and not {x["name"]: x for x in j["specs"]}["stability"]["passed"]
    p = list(peaks.values())
    assert p[1] > p[0] + 0.05 and abs(p[2] - p[0]) > 1e-3 and 0 < abs(p[3] - p[0]) < 0.05
    with pytest.raises(QFTInputError, match="loop"):
        verify(plant, G, F, specs, loop={"rate_hz": 400}, **kw)


def test_nyquist_count_ignores_the_numerical_spread_of_a_triple_pole_at_z_1():
    """The sampled paper loop (integrator x ZOH double integrator: a triple open-loop pole at
    z = 1, computed up to ~1e-4 off the circle) on a plant where the spread once crossed the
    contour radius: the Nyquist count must agree with the closed-loop poles (stable)."""
    import qftjax
    from qftjax.linear.margins import as_np
    from qftjax.linear.realisation import sampled_loop_parts
    from qftjax.linear.freqresp import rational_loop, series
    from qftjax.verify import plant_coeffs_np
    from sims.study import load_study
    qftjax.enable_x64()
    cfg = load_study("paper").problem
    samples = {"iyy": np.array([0.029939768621603358, 0.029, 0.023, 0.035]),
               "tau_m": np.array([0.03425738739779177, 0.03, 0.02, 0.04])}   # the first: a false "unstable" before
    P = plant_coeffs_np(cfg.plant, samples)
    Gd, Pd, dly = sampled_loop_parts(as_np(cfg.controller), P, cfg.loop)
    L = rational_loop(Gd, series(Pd, dly))
    assert np.all(stable_by_poles(L))
    assert np.all(nyquist_unstable_count(L, 10 * cfg.loop.nyquist_rad_s) == 0)


def test_verify_with_no_random_plants_checks_the_template_plants_only():
    import qftjax
    from sims.study import load_study
    qftjax.enable_x64()
    cfg = load_study("paper").problem
    samples = cfg.template_samples()
    r = verify(cfg.plant, cfg.controller, cfg.prefilter, list(cfg.specs), template_samples=samples,
               design_omegas=cfg.frequencies_rad_s, n_random=0, n_freq=60).to_json()
    assert r["n_plants_checked"] == len(next(iter(samples.values())))
