"""Scenarios and ``qftjax simulate``: settings validation, CLI runs on tiny batches, exit codes."""
from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from _plots import assert_png_drawn
from experiments.cli import main
from qftjax.config import shipped_config_text
from qftjax.errors import QFTInputError
from sims.scenarios import DEFAULTS, SCENARIOS, build_stacks, scenario_settings
from sims.study import STUDY_PRESETS, load_study, parse_study

# A minimal problem (the sections load_study requires); everything else takes the code defaults,
# which equal the shipped paper.toml (checked below).
BASE = """
[plant]
num = ["1"]
den = ["Iyy*tau_m", "Iyy", "0", "0"]
[plant.parameters]
Iyy = { nominal = 0.029, range = [0.023, 0.035] }
tau_m = { nominal = 0.03, range = [0.02, 0.04] }
[design]
frequencies_rad_s = [1.0, 10.0]
controller = { num = [0.38, 0.76, 0.38], den = [1, 0] }
prefilter = { num = [3], den = [1, 3] }
[[specs]]
type = "stability"
weight = 1.2
"""
# Tiny versions of every scenario (one compilation per stack and case; sensor noise and the
# navigation model on).
SMALL = """
[navigation]
enabled = true

[scenarios.step]
amplitudes_deg = [5.0, 15.0]
step_s = 0.8
lead_s = 0.2
n_plants = 2

[scenarios.disturbance]
modes = ["gimbal"]
duration_s = 4.5
n_plants = 2
stacks = ["arducopter"]

[scenarios.square]
side_m = 2.0
start_hold_s = 0.2
end_hold_s = 0.2
n_plants = 1
n_wind = 2
mc_flights = 2
stacks = ["qft_fuzzy"]

[scenarios.hover]
duration_s = 1.5
n_plants = 2
n_wind = 1
stacks = ["arducopter"]
"""


@pytest.fixture(scope="module")
def small_config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "small.toml"
    p.write_text(BASE + SMALL)
    return p


def _check_summary(out, scenario, stacks):
    s = json.loads((out / "summary.json").read_text())
    assert s["scenario"] == scenario
    assert s["cases"]
    for case, res in s["cases"].items():
        for st in stacks:
            m = res[st]
            assert m["n_ok"] == m["n_samples"] and m["status"]["ok"] == m["n_samples"]
            assert len(m["att_aad_deg"]) == 2 and len(m["pos_aad_m"]) == 3
            assert all(np.isfinite(m["att_aad_deg"])) and np.isfinite(m["pos_aad_norm_m"])
            assert 0.0 <= m["sat_fraction"] <= 1.0
            assert m["att_peak_deg"][0] >= m["att_aad_deg"][0]
            assert "recovery_definition" in m
        for name in ("attitude", "position", "trajectory_xy", "controls"):
            assert_png_drawn(out / f"{case}_{name}.png")
    return s


@pytest.mark.slow          # the scenarios run end to end in tests/test_run_quick.py
def test_cli_step_both_stacks(small_config, tmp_path):
    out = tmp_path / "step"
    assert main(["simulate", "--config", str(small_config), "--scenario", "step",
                 "--out", str(out)]) == 0
    s = _check_summary(out, "step", ("qft_fuzzy", "arducopter"))
    g = s["cases"]["gimbal"]
    for st in ("qft_fuzzy", "arducopter"):
        # the 15° step dominates: peak pitch deviation ≈ the step (sampled at 100 Hz, one tick
        # after the jump), less than 2× it
        assert 0.9 * 15.0 <= g[st]["att_peak_deg"][1] < 30.0
        assert set(g[st]["recovery_time_s"]) == {"5.0", "15.0"}
        assert set(g[st]["envelope"]) == {"5.0", "15.0"}
        for env in g[st]["envelope"].values():   # worst violation and inside fraction of the same samples
            assert np.isfinite(env["max_violation"]) and 0.0 <= env["inside_fraction"] <= 1.0
            assert (env["inside_fraction"] == 1.0) == (env["max_violation"] <= 0.02)
    assert set(g["comparison"]) == {"att_aad_deg", "pos_aad_norm_m"}
    assert s["run"]["config_sha256"]


@pytest.mark.slow          # the scenarios run end to end in tests/test_run_quick.py
def test_cli_disturbance_gimbal(small_config, tmp_path):
    out = tmp_path / "dist"
    assert main(["simulate", "--config", str(small_config), "--scenario", "disturbance",
                 "--out", str(out)]) == 0
    s = _check_summary(out, "disturbance", ("arducopter",))
    m = s["cases"]["gimbal"]["arducopter"]
    # 0.245 N·m hanging torque: a clear pitch deviation (≈14° for ArduCopter), attenuated to 10 %
    # of its peak within the run (≈1.3 s on nominal-like plants)
    assert m["att_peak_deg"][1] > 5.0 and m["att_peak_deg"][1] > 5 * m["att_peak_deg"][0]
    assert m["recovery_time_s"]["n_recovered"] == 2
    assert 0.3 < m["recovery_time_s"]["max"] < 2.0


@pytest.mark.slow          # the scenarios run end to end in tests/test_run_quick.py
def test_cli_square_and_hover(small_config, tmp_path):
    out = tmp_path / "sq"
    assert main(["simulate", "--config", str(small_config), "--scenario", "square",
                 "--out", str(out), "--seed", "3"]) == 0
    s = _check_summary(out, "square", ("qft_fuzzy",))
    assert s["settings"]["seed"] == 3 and s["reference_speed_m_s"] == 1.5
    m = s["cases"]["square"]["qft_fuzzy"]
    assert m["n_samples"] == 2
    # navigation on: deviation against the estimate too, and the estimate differs from truth
    assert len(m["pos_aad_est_m"]) == 3 and min(m["nav_err_aad_m"]) > 0.0
    assert s["navigation"]["enabled"] and "estimate" in s["position_deviation_measurable_in_flight"]
    assert len(s["waypoints_m"]) == 9
    mc = s["monte_carlo"]
    assert mc["n_flights"] == 2 and mc["stacks"]["qft_fuzzy"]["n_ok"] == 2
    assert set(mc["stacks"]["qft_fuzzy"]["pos_aad_m"]) == {"x", "y", "z"}
    import csv
    rows = list(csv.DictReader((out / "tables.csv").open()))
    assert list(rows[0]) == ["source", "case", "stack", "metric", "roll", "pitch", "yaw", "x", "y",
                             "z", "mean"]
    paper = {(r["stack"], r["metric"]): float(r["mean"]) for r in rows if r["source"].startswith("paper")}
    assert paper == {("qft_fuzzy", "att_aad_deg"): 0.51, ("arducopter", "att_aad_deg"): 1.28,
                     ("qft_fuzzy", "pos_aad_m"): 0.66, ("arducopter", "pos_aad_m"): 1.05}
    aad = next(r for r in rows if r["metric"] == "att_aad_deg" and r["case"] == "square")
    assert float(aad["roll"]) == pytest.approx(m["att_aad_deg"][0], rel=1e-5)
    assert float(aad["yaw"]) == pytest.approx(m["yaw_aad_deg"], rel=1e-5)
    tab = json.loads((out / "tables.json").read_text())
    assert len(tab["rows"]) == len(rows)
    for name in ("square_deviation.png", "monte_carlo_distributions.png"):
        assert_png_drawn(out / name)
    out = tmp_path / "hv"
    assert main(["simulate", "--config", str(small_config), "--scenario", "hover",
                 "--out", str(out), "--n-plants", "1"]) == 0
    s = _check_summary(out, "hover", ("arducopter",))
    assert s["cases"]["hover"]["arducopter"]["pos_peak_m"] < 2.0


def test_cli_bad_input_exit_2(small_config, tmp_path, capsys):
    out = tmp_path / "bad"
    assert main(["simulate", "--config", str(small_config), "--scenario", "loop",
                 "--out", str(out)]) == 2
    assert "scenario" in capsys.readouterr().err
    assert main(["simulate", "--config", str(small_config), "--scenario", "step",
                 "--out", str(out), "--n-plants", "0"]) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text(BASE + "\n[scenarios.step]\nstep_seconds = 2.0\n")
    assert main(["simulate", "--config", str(bad), "--scenario", "step", "--out", str(out)]) == 2
    assert "scenarios.step.step_seconds" in capsys.readouterr().err
    bad.write_text(shipped_config_text("paper", STUDY_PRESETS).replace('preset = "arducopter_default"',
                                                                        'preset = "solo"'))
    assert main(["simulate", "--config", str(bad), "--scenario", "hover", "--out", str(out)]) == 2
    assert not out.exists()


def test_shipped_config_sections_equal_code_defaults():
    import tomllib
    st = load_study("paper")
    for name in SCENARIOS:
        assert st.scenario(name).to_dict() == DEFAULTS[name]
    stacks, _ = build_stacks(st)
    # no [plant]; an empty [vehicle] (the built-in quadrotor: a study must state its vehicle)
    minimal = tomllib.loads("[vehicle]\n[design]\n" + BASE.split("[design]\n")[1])
    default, _ = build_stacks(parse_study(minimal))
    for st_name in ("qft_fuzzy", "arducopter"):
        a = jax.tree_util.tree_leaves(stacks[st_name])
        b = jax.tree_util.tree_leaves(default[st_name])
        assert len(a) == len(b) and all(np.allclose(x, y) for x, y in zip(a, b))


def test_envelope_check_on_synthetic_responses():
    from scipy import signal
    from sims.scenarios import _envelope, tracking_envelope
    t = np.arange(1, 301) * 0.01
    env = tracking_envelope(None)
    hi = signal.step(env[0], T=np.r_[0, t])[1][1:]
    lo = signal.step(env[1], T=np.r_[0, t])[1][1:]
    amp = np.radians(5.0)
    sp = np.zeros((2, 300, 2))
    sp[..., 1] = amp
    att = np.zeros((2, 300, 2))
    att[0, :, 1] = 0.5 * (hi + lo) * amp - amp          # inside the envelope
    att[1, :, 1] = (hi + 0.1) * amp - amp               # 0.1 above TU everywhere
    ev = dict(steps=[dict(t=0.0, amp_deg=5.0)])
    out = _envelope(ev, dict(axis="pitch", step_s=3.0), t, att, sp, np.array([True, True]), env)
    assert out["5.0"]["max_violation"] == pytest.approx(0.1, abs=1e-9)
    assert out["5.0"]["inside_fraction"] == 0.5
    from qftjax.specs import Spec
    specs = (Spec.from_dict({"type": "tracking", "upper": {"num": [1], "den": [1, 1]},
                             "lower": {"num": [1], "den": [1, 2, 1]}}),)
    np.testing.assert_array_equal(tracking_envelope(specs)[0][1], [1, 1])


def test_settings_validation_and_defaults():
    assert set(SCENARIOS) == {"step", "disturbance", "square", "hover"}
    s = scenario_settings("square")
    assert s["side_m"] == 20.0 and s["z_m"] == 5.0 and s["speed_m_s"] == 1.5
    assert scenario_settings("step")["amplitudes_deg"] == (5.0, 15.0, 25.0)     # frozen: a tuple
    assert scenario_settings("hover", n_plants=7)["n_plants"] == 7
    for name, kw in [("step", {"amplitudes_deg": [50.0]}), ("step", {"axis": "yaw"}),
                     ("disturbance", {"modes": ["tether"]}), ("hover", {"duration_s": -1.0}),
                     ("square", {"stacks": ["pid"]}), ("hover", {"n_plants": 0}),
                     ("square", {"corner": "round"}), ("square", {"mc_flights": -1}),
                     ("square", {"jerk_m_s3": 0.0})]:
        with pytest.raises(QFTInputError):
            scenario_settings(name, kw)
    assert DEFAULTS["disturbance"]["mass_kg"] == 0.1
    assert scenario_settings("square", {"mc_flights": 0, "radius_m": 0.0})["radius_m"] == 0.0


def test_settings_are_typed_per_scenario_and_cases_named():
    from dataclasses import FrozenInstanceError, fields

    from sims.scenarios import (
        SETTINGS_TYPES,
        STACKS,
        ScenarioCase,
        ScenarioSettings,
        scenario_cases,
    )
    for name in SCENARIOS:
        s = scenario_settings(name)
        assert isinstance(s, SETTINGS_TYPES[name]) and isinstance(s, ScenarioSettings)
        assert s.name == name and s.keys() == tuple(f.name for f in fields(s)) == tuple(DEFAULTS[name])
        assert s.to_dict() == DEFAULTS[name] and s == scenario_settings(name, s.to_dict())
        assert all(s[k] == getattr(s, k) for k in DEFAULTS[name])
    hover = scenario_settings("hover", n_plants=3)
    assert hover.n_plants == 3 and hover.duration_s == 20.0 and hover.stacks == STACKS
    assert "duration_s" in hover and "side_m" not in hover and hover.get("side_m", 1) == 1
    with pytest.raises(KeyError):
        hover["side_m"]
    with pytest.raises(AttributeError, match="HoverSettings"):
        _ = hover.side_m
    with pytest.raises(FrozenInstanceError):
        hover.n_plants = 1
    cases = scenario_cases("disturbance", scenario_settings("disturbance"))
    assert all(isinstance(c, ScenarioCase) for c in cases)
    assert [(c.name, c.mode, c.windy) for c in cases] == [("gimbal", "gimbal", False),
                                                         ("hover", "free", False)]
    assert cases[0].duration_s == 6.0 and cases[0].events["onset"] > 2.0
    assert [c.name for c in scenario_cases("disturbance", {**DEFAULTS["disturbance"],
                                                           "modes": ["hover", "gimbal"]})] == \
        ["hover", "gimbal"]                                  # a plain mapping works too, in order
    (step,) = scenario_cases("step", scenario_settings("step"))
    assert step.name == "gimbal" and [e["amp_deg"] for e in step.events["steps"]] == [5.0, 15.0, 25.0]
    assert step.duration_s == pytest.approx(1.0 + 3 * 2 * 3.0)


def test_param_file_in_config(tmp_path):
    import tomllib
    pf = tmp_path / "iris.param"
    pf.write_text("ATC_RAT_PIT_P,0.2\nSYSID_THISMAV,1\n")
    doc = tomllib.loads(BASE)
    st = parse_study({**doc, "arducopter": {"preset": "iris_plus", "param_file": str(pf),
                                            "overrides": {"ATC_RAT_PIT_I": 0.3}}})
    stacks, notes = build_stacks(st)
    P = stacks["arducopter"].attitude.params
    assert float(P.ATC_RAT_PIT_P) == 0.2 and float(P.ATC_RAT_PIT_I) == 0.3
    assert float(P.ATC_RAT_RLL_P) == 0.18225
    assert notes["arducopter_param_file_unknown"] == ["SYSID_THISMAV"]
    with pytest.raises(QFTInputError):
        parse_study({**doc, "arducopter": {"param_file": str(tmp_path / "missing.param")}})


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["disturbance", "square", "hover"])
def test_cli_all_scenarios_both_stacks(scenario, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE + f"""
[scenarios.{scenario}]
n_plants = 2
""" + ("duration_s = 3.0\n" if scenario == "hover" else "")
        + ("side_m = 6.0\nmc_flights = 0\n" if scenario == "square" else ""))
    out = tmp_path / scenario
    assert main(["simulate", "--config", str(cfg), "--scenario", scenario, "--out", str(out)]) == 0
    _check_summary(out, scenario, ("qft_fuzzy", "arducopter"))


def test_recovery_time_helpers():
    import math
    from sims.scenarios import _first_below_after_peak, _last_exceed
    t = np.arange(100) * 0.01
    err = np.exp(-((t - 0.3) / 0.1) ** 2)          # peak 1 at 0.3 s
    assert _last_exceed(t, err, 0.1, 0.0) == pytest.approx(t[np.flatnonzero(err > 0.1)[-1]])
    assert _last_exceed(t, np.ones(100), 0.1, 0.0) == math.inf      # never settles
    assert _last_exceed(t, np.zeros(100), 0.1, 0.0) == 0.0
    tb = _first_below_after_peak(t, err, 0.1, 0.1)
    assert tb == pytest.approx(t[30 + np.flatnonzero(err[30:] <= 0.1)[0]] - 0.1)
    assert _first_below_after_peak(t, np.ones(100), 0.1, 0.0) == math.inf


def test_square_reference_is_the_scurve_and_navigation_section_is_typed():
    from sims.scenarios import scenario_cases
    from sims.scurve import SCurveTrajectory
    s = scenario_settings("square")
    (c,) = scenario_cases("square", s)
    tr, dur, ev = c.trajectory, c.duration_s, c.events
    assert c.name == "square" and c.mode == "free"
    assert isinstance(tr, SCurveTrajectory) and c.windy and dur == tr.duration
    t = np.linspace(0.0, dur, 20001)
    acc = np.asarray(jax.vmap(lambda x: tr.at(x).acc)(t))
    a = np.linalg.norm(acc[:, :2], axis=1)
    # jerk-limited, corners blended: the reference acceleration never steps and stays within
    # sqrt(2) WPNAV_ACCEL (the 90° blend peak); the old rest-to-rest planner stepped to 2.5 m/s²
    assert a.max() <= np.sqrt(2) * s["accel_m_s2"] + 1e-6
    assert np.abs(np.diff(acc[:, :2], axis=0)).max() <= s["jerk_m_s3"] * (t[1] - t[0]) * 1.5 + 1e-6
    assert len(ev["waypoints"]) == 9
    st = load_study("paper")
    assert st.navigation.enabled and st.navigation.gps_rate_hz == 5.0
    import tomllib
    raw = {**tomllib.loads("[design]\n" + BASE.split("[design]\n")[1]), "vehicle": {}}
    assert not parse_study(raw).navigation.enabled                  # code default: off
    for nav, field in ((dict(gps_h_nois=1.0), "navigation.gps_h_nois"),
                       (dict(enabled=True, rate_hz=50.0, gps_rate_hz=5.0, baro_rate_hz=10.0),
                        "navigation.rate_hz"),
                       (dict(enabled="yes"), "navigation.enabled")):
        with pytest.raises(QFTInputError, match=field):
            parse_study({**raw, "navigation": nav})
