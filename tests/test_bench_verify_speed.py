"""Benchmark verify_speed: the python-control reference realises the flown controller as qftjax
does, and (slow) the quick run through ``qftjax bench``: JSON fields, agreement, the extrapolation
and speed-ups consistent with the recorded times and counts, both qftjax configurations (poles
only, the default; with the Nyquist cross-check) timed and checked (the 50x speed target is the
benchmark's to report, not asserted here)."""
import json

import numpy as np
import pytest


def test_reference_controller_realisation_matches_qftjax():
    import control as ct

    from experiments.benchmarks.verify_speed import (
        PythonControlVerifier,
        _filtered_controller,
        problem,
    )
    from qftjax.linear.realisation import sampled_controller, with_derivative_filter
    from qftjax.linear.freqresp import freqresp_np
    cfg, _, _, _ = problem(200)
    w = np.logspace(-2, 3, 40)
    c = _filtered_controller(ct, cfg.controller.num, cfg.controller.den, cfg.loop)
    ref = freqresp_np(with_derivative_filter(cfg.controller, cfg.loop.derivative_filter_hz, cfg.loop.filter_mode), w)
    np.testing.assert_allclose(c(1j * w), ref, rtol=1e-9)
    r = PythonControlVerifier(cfg, 50)
    Gd, Fd = sampled_controller(cfg.controller, cfg.loop, cfg.prefilter)
    z = np.exp(1j * w * cfg.loop.dt)
    np.testing.assert_allclose(r.Cd(z), freqresp_np(Gd, w), rtol=1e-8)
    np.testing.assert_allclose(r.Fd(z), freqresp_np(Fd, w), rtol=1e-8)


@pytest.mark.slow
def test_bench_quick(tmp_path):
    from experiments.benchmarks.verify_speed import MARGIN_TOL_DB
    from experiments.cli import main
    assert main(["bench", "--only", "verify_speed", "--quick", "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "verify_speed.json").read_text())
    assert r["benchmark"] == "verify_speed" and r["quick"] is True
    s = r["size"]
    assert s["n_plants"] == 500 and s["n_frequencies_requested"] == 300
    assert r["python_control"]["extrapolated_from_n_plants"] == 20
    q, pc = r["qftjax"], r["python_control"]
    # the extrapolation is the measured per-plant time times the plant count; the half subset is
    # every other plant of the subset
    assert pc["per_plant_s"] == pytest.approx(pc["measured_s"] / 20, rel=1e-12)
    assert pc["half_subset_n_plants"] == 10
    assert pc["per_plant_s_at_half_subset"] == pytest.approx(pc["measured_half_subset_s"] / 10, rel=1e-12)
    assert pc["extrapolated_total_s"] == pytest.approx(pc["per_plant_s"] * s["n_plants"], rel=1e-12)
    assert s["n_template_plants"] + s["n_random_plants"] == s["n_plants"]
    assert 0.5 < pc["per_plant_ratio_full_to_half_subset"] < 2.0
    a = r["accuracy"]
    assert a["tolerances"]["margin_db"] == MARGIN_TOL_DB
    for key in ("continuous", "sampled"):
        assert a[key]["max_abs_margin_diff_db"] <= MARGIN_TOL_DB
        assert a[key]["stability_verdicts_agree"] and a[key]["pass_verdicts_agree"]
        assert a[key]["agree"]
    assert a["verify_on_subset_max_abs_diff_db"] <= MARGIN_TOL_DB and a["agree"] and r["speedup_counts"]
    assert r["speedup_warm"] == pytest.approx(pc["extrapolated_total_s"] / q["warm_s"], rel=1e-12)
    assert r["target_speedup"] == 50.0 and r["met"] == (a["agree"] and r["speedup_warm"] >= 50.0)
    assert "cpu_count" in r["machine"]
    # both configurations timed, each with its own equal-accuracy check and recorded method
    c = r["configurations"]
    assert set(c) == {"default_poles", "nyquist_cross_check"}
    assert c["default_poles"]["nyquist_cross_check"] is False and c["nyquist_cross_check"]["nyquist_cross_check"] is True
    assert c["default_poles"]["stability_method"] == ["poles", "poles"]
    assert c["nyquist_cross_check"]["stability_method"] == ["nyquist+poles", "nyquist+poles"]
    for k in c.values():
        # warm: the best of the quick run's 2 warm calls; cold: a fresh process's first call (it
        # ran: no error); the speed-ups are the python-control total over these times
        assert len(k["warm_runs_s"]) == 2 and k["warm_s"] == min(k["warm_runs_s"])
        assert "error" not in k["cold"] and k["cold_s"] == k["cold"]["cold_s"]
        assert k["speedup_warm"] == pytest.approx(pc["extrapolated_total_s"] / k["warm_s"], rel=1e-12)
        assert k["speedup_cold"] == pytest.approx(pc["extrapolated_total_s"] / k["cold_s"], rel=1e-12)
        assert k["met"] == (k["accuracy"]["agree"] and k["speedup_warm"] >= r["target_speedup"])
        assert k["accuracy"]["agree"] and k["speedup_counts"] and isinstance(k["met"], bool)
        for key in ("continuous", "sampled"):
            assert k["accuracy"][key]["stability_verdicts_agree"] and k["accuracy"][key]["pass_verdicts_agree"]
    assert c["default_poles"]["accuracy"] == a and r["speedup_warm"] == c["default_poles"]["speedup_warm"]
    assert r["configurations_agree_on_the_full_plant_set"]["all"]
    assert q["warm_s_nyquist_cross_check"] == c["nyquist_cross_check"]["warm_s"]
