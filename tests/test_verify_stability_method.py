"""[verification] nyquist_cross_check: how the verifier decides closed-loop stability.

Rational loops (no plant delay; the sampled loop always, its integer delays being poles at z = 0)
are decided by their closed-loop poles; ``nyquist_cross_check = true`` adds the Nyquist winding
count (both must say stable); a continuous loop with a plant delay is always decided by Nyquist.
The JSON records the test (``stability.method``). Both settings must give the same verdicts, on
stable and unstable loops, with and without a delay; the blocked (cache-sized) evaluation must
not change any result."""
import numpy as np
import pytest

import qftjax
from qftjax.config.files import parse_toml
from qftjax.config.problem import parse_config
from qftjax.errors import QFTInputError
from qftjax.linear.margins import margins, nyquist_unstable_count, stable_by_poles
from qftjax.linear.tf import tf
from qftjax.loop import SampledLoop
from qftjax.plant_verdicts import plant_verdicts
from qftjax.plants import UncertainPlant
from qftjax.specs import Spec, Weight
from qftjax.uncertainty import ParameterBox
from qftjax.verify import stability_method, verification_samples, verify

qftjax.enable_x64()

BASE = """
name = "cross-check"
[plant]
num = ["k"]
den = ["1", "1", "0"]
[plant.parameters]
k = { nominal = 2.0, range = [1.0, 3.0] }
[design]
frequencies_rad_s = [0.1, 1, 10]
controller = { num = [1, 1], den = [0.01, 1] }
[[specs]]
type = "stability"
weight = 1.2
[verification]
n_random = 4
%s
"""


def _cfg(extra=""):
    text = BASE % extra
    return parse_config(parse_toml(text, "test"), text=text)


# ------------------------------------------------------------------------------- config
def test_flag_defaults_off_and_parses_true_false():
    assert _cfg().verification.nyquist_cross_check is False
    assert _cfg("nyquist_cross_check = true").verification.nyquist_cross_check is True
    assert _cfg("nyquist_cross_check = false").verification.nyquist_cross_check is False


@pytest.mark.parametrize("value", ['"yes"', '"true"', "1", "0", "[true]"])
def test_bad_flag_value_is_a_clear_input_error(value):
    with pytest.raises(QFTInputError) as e:
        _cfg(f"nyquist_cross_check = {value}")
    assert e.value.field == "verification.nyquist_cross_check"
    assert "true or false" in str(e.value)


def test_misspelt_flag_gets_a_hint():
    with pytest.raises(QFTInputError) as e:
        _cfg("nyquist_crosscheck = true")
    assert "did you mean 'nyquist_cross_check'" in str(e.value)


def test_flag_reaches_the_verifier_through_the_config():
    """design_study.verify_into (qftjax design / qftjax run) passes the config's flag on."""
    from experiments.design_study import verify_into
    for flag, method in ((False, "poles"), (True, "nyquist+poles")):
        cfg = _cfg(f"nyquist_cross_check = {str(flag).lower()}")
        vj = verify_into(cfg, cfg.controller, cfg.prefilter, None, write=False)
        assert vj["stability"]["method"] == method and vj["stability"]["nyquist_cross_check"] is flag
        assert vj["stability"]["all_stable"]


# ------------------------------------------------------------------------------ examples
@pytest.fixture(scope="module")
def unstable_plant():
    """P = k/(s - 1) (an open-loop unstable plant) under G = 2(s + 10)/(s + 20): the closed-loop
    polynomial s^2 + (19 + 2k) s + (20k - 20) is Hurwitz iff k > 1 (the grid avoids the
    marginal k = 1)."""
    box = ParameterBox.from_dict({"k": {"nominal": 1.5, "range": [0.6, 2.1]}})
    plant = UncertainPlant.from_expressions(["k"], ["1", "-1"], box)
    return plant, tf([2.0, 20.0], [1.0, 20.0]), box.sample(7, "grid", include_nominal=True)


@pytest.fixture(scope="module")
def delay_plant():
    """P = k e^{-s tau}/(s (s + 1)) under G = 1, tau = 0.05 s (20 samples at 400 Hz): stable iff
    k is below the delay's critical gain (~20: phase -180 deg at ~4.45 rad/s), so k in [5, 40]
    is mixed."""
    box = ParameterBox.from_dict({"k": {"nominal": 10.0, "range": [5.0, 40.0]}})
    plant = UncertainPlant.from_expressions(["k"], ["1", "1", "0"], box, delay="0.05")
    return plant, tf([1.0], [1.0]), box.sample(9, "grid", include_nominal=True)


SPECS = [Spec("stability", Weight(2.0)), Spec("output_disturbance", Weight(tf([2.0, 0.0], [1.0, 1.0])))]


def _both(plant, G, samples, loop=None, n_random=20):
    kw = dict(template_samples=samples, design_omegas=[0.1, 1.0, 10.0], n_random=n_random, seed=3, n_freq=300,
              loop=loop, step_envelope=False)
    return (verify(plant, G, None, SPECS, nyquist_cross_check=False, **kw).to_json(),
            verify(plant, G, None, SPECS, nyquist_cross_check=True, **kw).to_json())


def _parts(j):
    return [j] + ([j["discrete"]] if "discrete" in j else [])


def _same_verdicts(off, on):
    assert off["passed"] == on["passed"]
    for a, b in zip(_parts(off), _parts(on)):
        for key in ("all_stable", "n_unstable", "first_unstable_plant", "min_phase_margin_deg",
                    "min_gain_margin_db", "max_peak_T"):
            assert a["stability"][key] == b["stability"][key], key
        assert [s["worst_margin_db"] for s in a["specs"]] == [s["worst_margin_db"] for s in b["specs"]]
        assert a["stability"]["nyquist_cross_check"] is False and b["stability"]["nyquist_cross_check"] is True
        assert "n_pole_nyquist_disagreements" not in a["stability"]
        # a plant within the Nyquist contour's offset of the boundary (marginal) may be counted
        # stable by Nyquist and unstable by its poles: the verdict is then unstable either way
        if b["stability"]["method"] == "nyquist+poles":
            assert isinstance(b["stability"]["n_pole_nyquist_disagreements"], int)


def test_stable_loops_same_verdict_both_settings_method_recorded():
    box = ParameterBox.from_dict({"k": {"nominal": 35.0, "range": [28.6, 43.5]},
                                  "tau": {"nominal": 0.03, "range": [0.02, 0.04]}})
    plant = UncertainPlant.from_expressions(["k"], ["tau", "1", "0", "0"], box)
    off, on = _both(plant, tf([0.38, 0.76, 0.38], [1.0, 0.0]), box.sample(3, "grid", include_nominal=True),
                    SampledLoop(400.0, 20.0))
    _same_verdicts(off, on)
    assert on["stability"]["n_pole_nyquist_disagreements"] == on["discrete"]["stability"]["n_pole_nyquist_disagreements"] == 0
    assert off["stability"]["all_stable"] and off["discrete"]["stability"]["all_stable"]
    assert off["stability"]["method"] == off["discrete"]["stability"]["method"] == "poles"
    assert on["stability"]["method"] == on["discrete"]["stability"]["method"] == "nyquist+poles"
    assert "nyquist_inconclusive" not in off["stability"] and on["stability"]["nyquist_inconclusive"] == 0


def test_open_loop_unstable_plant_same_verdicts_and_correct(unstable_plant):
    plant, G, samples = unstable_plant
    off, on = _both(plant, G, samples, SampledLoop(400.0, None, "derivative", 1))
    _same_verdicts(off, on)
    s = verification_samples(plant, samples, 20, 3)
    n_bad = int(np.sum(s["k"] <= 1.0))
    assert 0 < n_bad < len(s["k"])
    assert off["stability"]["n_unstable"] == n_bad and not off["passed"]
    # the Nyquist count agrees with the poles on this open-loop unstable plant (its pole at s = 1
    # is a real one, not the numerical spread of a repeated root on the axis)
    assert on["stability"]["n_pole_nyquist_disagreements"] == 0 and on["stability"]["nyquist_inconclusive"] == 0
    # per plant: both settings, both loops, against the closed-loop polynomial's Hurwitz test
    pv = {flag: plant_verdicts(plant, G, None, SPECS, s, [0.1, 1.0, 10.0], 300, SampledLoop(400.0, None),
                               nyquist_cross_check=flag) for flag in (False, True)}
    np.testing.assert_array_equal(pv[False]["continuous"]["stable"], s["k"] > 1.0)
    for part in ("continuous", "sampled"):
        np.testing.assert_array_equal(pv[False][part]["stable"], pv[True][part]["stable"])
        np.testing.assert_array_equal(pv[False][part]["passed"], pv[True][part]["passed"])
    assert pv[False]["sampled"]["stability_method"] == "poles"
    assert pv[True]["sampled"]["stability_method"] == "nyquist+poles"


def test_delay_plant_always_nyquist_same_verdicts(delay_plant):
    plant, G, samples = delay_plant
    off, on = _both(plant, G, samples, SampledLoop(400.0, None, "derivative", 0))
    _same_verdicts(off, on)
    # the continuous loop has a delay: Nyquist whatever the flag; the sampled loop is rational
    assert off["stability"]["method"] == on["stability"]["method"] == "nyquist"
    assert off["discrete"]["stability"]["method"] == "poles"
    assert on["discrete"]["stability"]["method"] == "nyquist+poles"
    s = verification_samples(plant, samples, 20, 3)
    n = off["stability"]["n_unstable"]
    assert 0 < n < len(s["k"])
    # the unstable plants are the high-gain ones, by either loop
    pv = plant_verdicts(plant, G, None, SPECS, s, [0.1, 1.0, 10.0], 300, SampledLoop(400.0, None, "derivative", 0))
    st = pv["continuous"]["stable"]
    assert st.sum() == len(st) - n and np.max(s["k"][st]) < np.min(s["k"][~st])
    assert off["discrete"]["stability"]["n_unstable"] == int(np.sum(~pv["sampled"]["stable"]))


def test_stability_method_rules():
    assert stability_method(tf([1.0], [1.0, 1.0])) == "poles"
    assert stability_method(tf([1.0], [1.0, 1.0]), nyquist_cross_check=True) == "nyquist+poles"
    assert stability_method(tf([1.0], [1.0, 1.0], delay=0.1)) == "nyquist"
    assert stability_method(tf([1.0], [1.0, 1.0], delay=0.1), nyquist_cross_check=True) == "nyquist"
    d = tf([1.0], [1.0, -0.5], dt=0.01)
    assert stability_method(d) == "poles" and stability_method(d, True) == "nyquist+poles"


def test_pole_test_not_fooled_by_the_triple_pole_at_z_1():
    """The sampled paper loop (a triple open-loop pole at z = 1) on the plant that once gave a
    false 'unstable' (then from the Nyquist contour): the default pole-only verdict is stable."""
    from sims.study import load_study
    cfg = load_study("paper").problem
    samples = {"iyy": np.array([0.029939768621603358, 0.029, 0.023, 0.035]),
               "tau_m": np.array([0.03425738739779177, 0.03, 0.02, 0.04])}
    for flag in (False, True):
        r = verify(cfg.plant, cfg.controller, cfg.prefilter, list(cfg.specs), template_samples=samples,
                   design_omegas=cfg.frequencies_rad_s, n_random=0, n_freq=200, loop=cfg.loop,
                   step_envelope=False, nyquist_cross_check=flag).to_json()
        assert r["stability"]["all_stable"] and r["discrete"]["stability"]["all_stable"], flag


def test_blocking_does_not_change_results(monkeypatch, unstable_plant):
    """The plants x frequencies work in blocks: one plant per block and one block for all give
    the same report, bit for bit."""
    import qftjax.linear.margins as M
    box = ParameterBox.from_dict({"k": {"nominal": 35.0, "range": [28.6, 43.5]},
                                  "tau": {"nominal": 0.03, "range": [0.02, 0.04]}})
    plant = UncertainPlant.from_expressions(["k"], ["tau", "1", "0", "0"], box)
    specs = SPECS + [Spec("tracking", upper=tf([25 / 6, 25.0], [1.0, 8.0, 25.0]),
                          lower=tf([100.0], [1.0, 17.0, 80.0, 100.0])),
                     Spec("input_disturbance", Weight(0.05)), Spec("control_effort", Weight(20.0))]
    kw = dict(template_samples=box.sample(3, "grid", include_nominal=True), design_omegas=[0.1, 100.0],
              n_random=15, seed=0, n_freq=250, loop=SampledLoop(400.0, 20.0), step_envelope=False,
              nyquist_cross_check=True)
    G, F = tf([0.38, 0.76, 0.38], [1.0, 0.0]), tf([3.0], [1.0, 3.0])
    out = []
    for points in (1, 10 ** 9):
        monkeypatch.setattr(M, "BLOCK_POINTS", points)
        out.append(verify(plant, G, F, specs, **kw).to_json())
    assert out[0] == out[1]


def test_margins_from_a_given_response_equal_margins_evaluated():
    """margins(L, w, Lw) with Lw = L(jw) computed by the caller equals margins(L, w)."""
    from qftjax.linear.freqresp import freqresp_np
    w = np.logspace(-3, 4, 2000)
    L = tf(np.array([[5.0], [40.0], [2.0]]), np.array([[1.0, 3.0, 3.0, 1.0]] * 3))
    a, b = margins(L, w), margins(L, w, freqresp_np(L, w))
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-12, err_msg=k)
    assert np.array_equal(stable_by_poles(L), [True, False, True])


def test_nyquist_counts_a_slow_open_loop_unstable_pole():
    """An isolated open-loop pole just beyond the boundary (s = 1 with the contour's range at
    1e4 rad/s; z = e^{T} at 400 Hz) is a real pole, not the numerical spread of a repeated root
    on the axis: the count must include it (it once took any root within 1e-3·w_max of the axis,
    or 1e-2 of the unit circle, for such spread, and counted these loops stable)."""
    from qftjax.linear.margins import NpTF
    from qftjax.linear.realisation import sampled_loop_parts
    from qftjax.linear.freqresp import rational_loop, series
    k = np.array([0.6, 0.9, 1.1, 2.0])
    # G = 2(s + 10)/(s + 20), P = k/(s - 1): one closed-loop pole in Re s > 0 iff k < 1
    L = tf((2.0 * k)[:, None] * np.array([1.0, 10.0]), np.tile([1.0, 19.0, -20.0], (4, 1)))
    np.testing.assert_array_equal(nyquist_unstable_count(L, 1e4), (k < 1).astype(float))
    P = NpTF(k[:, None], np.tile([1.0, -1.0], (4, 1)), np.zeros(4), None)
    Gd, Pd, dly = sampled_loop_parts(tf([2.0, 20.0], [1.0, 20.0]), P, SampledLoop(400.0, None, "derivative", 1))
    Ld = rational_loop(Gd, series(Pd, dly))
    np.testing.assert_array_equal(nyquist_unstable_count(Ld, 1e4) == 0, stable_by_poles(Ld))
    np.testing.assert_array_equal(stable_by_poles(Ld), k > 1)
