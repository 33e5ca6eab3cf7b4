"""One typed config: parsed and validated once (every section), the vehicle described once, the
flown loop described once ([loop]), and every bad input a QFTInputError naming its key path."""
from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from experiments.cli import main
from qftjax.config import load_config, parse_config, shipped_config_text
from qftjax.errors import QFTInputError
from qftjax.templates import compute_template
from sims.study import STUDY_PRESETS, load_study, parse_study

PAPER_TEXT = shipped_config_text("paper", STUDY_PRESETS)
# today's explicit [plant] of the paper problem (before the vehicle was described once)
OLD_PLANT = """
[plant]
num = ["1"]
den = ["Iyy*tau_m", "Iyy", "0", "0"]
delay = 0.0
[plant.parameters]
Iyy = { nominal = 0.029, range = [0.023, 0.035] }
tau_m = { nominal = 0.03, range = [0.02, 0.04] }
"""


def paper_raw() -> dict:
    return tomllib.loads(PAPER_TEXT)


def edited(path: str, value) -> dict:
    """The paper document with one dotted key set (a missing table is created)."""
    raw = paper_raw()
    node, parts = raw, path.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return raw


@pytest.fixture(scope="module")
def paper():
    return load_study("paper")


def test_vehicle_plant_equals_the_explicit_plant(paper):
    raw = tomllib.loads(OLD_PLANT)
    old_doc = {k: v for k, v in paper_raw().items() if k in ("name", "template", "design", "specs",
                                                            "verification", "loop")}
    old_doc["design"] = {k: v for k, v in old_doc["design"].items() if k != "axis"}
    old = parse_config({**old_doc, **raw})
    new = paper.problem
    assert new.plant.box.names == ("iyy", "tau_m") and old.plant.box.names == ("Iyy", "tau_m")
    s_old, s_new = old.template_samples(), new.template_samples()
    np.testing.assert_array_equal(s_old["Iyy"], s_new["iyy"])
    np.testing.assert_array_equal(s_old["tau_m"], s_new["tau_m"])
    assert len(s_new["iyy"]) == 101                      # nominal + 10 x 10 grid
    w = new.frequencies_rad_s
    t_old = compute_template(old.plant, s_old, w)
    t_new = compute_template(new.plant, s_new, w)
    np.testing.assert_allclose(np.asarray(t_new.points), np.asarray(t_old.points), rtol=0, atol=1e-12)


def test_vehicle_plant_matches_hover_linearisation(paper):
    from sims.vehicle.linearise import axis_transfer_functions
    from sims.vehicle.params import make_params
    s = paper.vehicle.sample(3, seed=4, method="uniform")
    w = np.array([0.3, 3.0, 30.0, 300.0])
    for axis, inertia in (("pitch", "iyy"), ("roll", "ixx")):
        from sims.vehicle.axis_model import attitude_plant
        plant = attitude_plant(paper.vehicle, axis)
        for i in range(3):
            p = make_params({k: v[i] for k, v in s.items()}, frame=paper.vehicle.frame)
            ref = axis_transfer_functions(p)[axis]
            got = plant.freqresp({inertia: np.array([s[inertia][i]]), "tau_m": np.array([s["tau_m"][i]])}, w)
            np.testing.assert_allclose(np.asarray(got)[0], np.asarray(ref.freqresp(w)), rtol=1e-6)


def test_fixed_vehicle_values_stay_fixed():
    st = parse_study(edited("vehicle.tau_m", 0.03))
    assert st.problem.plant.box.uncertain == ("iyy",)
    st = parse_study(edited("design.axis", "roll"))
    assert st.problem.plant.box.names == ("ixx", "tau_m")


def test_plant_and_vehicle_together_refused():
    raw = {**paper_raw(), **tomllib.loads(OLD_PLANT)}
    with pytest.raises(QFTInputError) as e:
        parse_study(raw)
    assert e.value.field == "plant" and "once" in e.value.allowed


@pytest.mark.parametrize("path,value,field,hint", [
    ("vehicl", {"mass": 1.5}, "vehicl", "vehicle"),
    ("scenarios.sqaure", {"side_m": 2.0}, "scenarios.sqaure", "square"),
    ("scenarios.square.sped_m_s", 1.0, "scenarios.square.sped_m_s", "speed_m_s"),
    ("vehicle.mas", 1.5, "vehicle.mas", "mass"),
    ("wind.mean_sped_kmh", 1.0, "wind.mean_sped_kmh", "mean_speed_kmh"),
    ("sensors.lowpas_hz", 1.0, "sensors.lowpas_hz", "lowpass_hz"),
    ("sim.duraton_s", 1.0, "sim.duraton_s", "duration_s"),
    ("fuzzy.x.error_rnge_m", 1.0, "fuzzy.x.error_rnge_m", "error_range_m"),
    ("attitude.yaw_rate_pp", 1.0, "attitude.yaw_rate_pp", "yaw_rate_p"),
    ("arducopter.overrides.ATC_RAT_PIT_PP", 0.1, "arducopter.overrides.ATC_RAT_PIT_PP", "ATC_RAT_PIT_P"),
    ("design.tune.n_start", 8, "design.tune.n_start", "n_starts"),
    ("design.tune.prefilter.real_zero", 1, "design.tune.prefilter.real_zero", "real_zeros"),
    ("loop.rate", 400.0, "loop.rate", "rate_hz"),
    ("verification.n_randm", 3, "verification.n_randm", "n_random"),
    ("template.methd", "grid", "template.methd", "method"),
])
def test_unknown_keys_everywhere_with_hint(path, value, field, hint):
    with pytest.raises(QFTInputError) as e:
        parse_study(edited(path, value))
    assert e.value.field == field and f"did you mean {hint!r}" in e.value.allowed


@pytest.mark.parametrize("path,value,field", [
    ("vehicle.mass", "1.5", "vehicle.mass"),
    ("vehicle.mass", [1.5], "vehicle.mass"),
    ("vehicle.mass", {"nominal": "1.5", "range": [1.4, 1.6]}, "vehicle.mass.nominal"),
    ("vehicle.iyy", {"nominal": 0.029, "range": [0.035, 0.023]}, "vehicle.iyy.range"),
    ("vehicle.iyy", {"nominal": 0.05, "range": [0.023, 0.035]}, "vehicle.iyy.range"),
    ("vehicle.tau_m", -0.03, "vehicle.tau_m"),
    ("vehicle.arm", 0.0, "vehicle.arm"),
    ("vehicle.mass", math.nan, "vehicle.mass"),
    ("wind.gust_amplitude_m_s", ["a", 0, 0], "wind.gust_amplitude_m_s[0]"),
    ("wind.mean_speed_kmh", math.inf, "wind.mean_speed_kmh"),
    ("sensors.pos_noise_m", -1.0, "sensors.pos_noise_m"),
    ("sim.pos_rate_hz", "100", "sim.pos_rate_hz"),
    ("sim.substeps", 0, "sim.substeps"),
    ("attitude.torque_max_nm", [1.0, -1.0, 1.0], "attitude.torque_max_nm[1]"),
    ("attitude", [1, 2], "attitude"),
    ("fuzzy.x", 3.0, "fuzzy.x"),
    ("fuzzy.x.output_range_deg", [15.0, -15.0], "fuzzy.x.output_range_deg"),
    ("arducopter.preset", "solo", "arducopter.preset"),
    ("arducopter.overrides.ATC_RAT_PIT_P", "x", "arducopter.overrides.ATC_RAT_PIT_P"),
    ("scenarios.square.speed_m_s", -1.5, "scenarios.square.speed_m_s"),
    ("scenarios.step.amplitudes_deg", [90.0], "scenarios.step.amplitudes_deg"),
    ("scenarios.hover", [1], "scenarios.hover"),
    ("loop.rate_hz", "400", "loop.rate_hz"),
    ("loop.rate_hz", 0.0, "loop.rate_hz"),
    ("loop.derivative_filter_hz", 300.0, "loop.derivative_filter_hz"),
    ("loop.computation_delay_samples", 1.5, "loop.computation_delay_samples"),
    ("loop.filter_mode", "both", "loop.filter_mode"),
    ("loop.prewarp_rad_s", 0, "loop.prewarp_rad_s"),
    ("loop.prewarp_rad_s", 5000.0, "loop.prewarp_rad_s"),
    ("design.tune.n_starts", "64", "design.tune.n_starts"),
    ("design.tune.proper", 1, "design.tune.proper"),
    ("design.tune.tracking_margin_db", 7.0, "design.tune.tracking_margin_db"),
    ("design.tune.tighten_margin_db", 7.0, "design.tune.tighten_margin_db"),
    ("design.tune.tighten_margin_db", True, "design.tune.tighten_margin_db"),
    ("design.phase_step_deg", "1", "design.phase_step_deg"),
    ("design.frequencies_rad_s", ["1", 2.0], "design.frequencies_rad_s[0]"),
    ("design.controller", {"num": ["a"], "den": [1, 0]}, "design.controller.num[0]"),
    ("design.axis", "yaw", "design.axis"),
    ("verification.step_time_s", -1.0, "verification.step_time_s"),
    ("verification.seed", 1.5, "verification.seed"),
    ("template.n", 0, "template.n"),
    ("name", 3, "name"),
])
def test_bad_values_are_input_errors(path, value, field):
    with pytest.raises(QFTInputError) as e:
        parse_study(edited(path, value))
    assert e.value.field == field, (e.value.field, str(e.value))


def test_spec_weight_strings_refused():
    raw = paper_raw()
    raw["specs"][1]["weight"] = {"num": ["1.5", 0], "den": [1, 5]}
    with pytest.raises(QFTInputError) as e:
        parse_study(raw)
    assert e.value.field == "specs[1].weight.num[0]"


@pytest.mark.parametrize("path,value,where", [
    ("sim.att_rate_hz", 400.0, "[loop] rate_hz"),
    ("attitude.filter_hz", 20.0, "[loop] derivative_filter_hz"),
    ("attitude.filter_mode", "error", "[loop] filter_mode"),
    ("attitude.prewarp_rad_s", 0.0, "[loop] prewarp_rad_s"),
    ("design.tune.rate_hz", 400.0, "[loop] rate_hz"),
    ("design.tune.derivative_filter_hz", 20.0, "[loop] derivative_filter_hz"),
    ("design.tune.delay_samples", 1, "[loop] computation_delay_samples"),
    ("design.tune.filter_mode", "derivative", "[loop] filter_mode"),
    ("verification.discrete", {"rate_hz": 400}, "[loop]"),
])
def test_moved_loop_keys_say_where(path, value, where):
    with pytest.raises(QFTInputError) as e:
        parse_study(edited(path, value))
    assert e.value.field == path and "moved" in e.value.allowed and where in e.value.allowed


def test_verified_and_flown_loop_are_one_object():
    from qftjax.verify import verify
    from sims.scenarios import build_stacks
    for rate in (400.0, 200.0):
        st = parse_study(edited("loop.rate_hz", rate))
        assert st.loop is st.problem.loop and st.loop.rate_hz == rate
        assert st.sim.att_rate_hz == rate and st.sim.dt_att == pytest.approx(1 / rate)
        q = build_stacks(st)[0]["qft_fuzzy"].attitude
        assert q.filter_mode == st.loop.filter_mode and float(q.filter_hz) == st.loop.derivative_filter_hz
        p = st.problem
        v = verify(p.plant, p.controller, p.prefilter, list(p.specs), template_samples=p.template_samples(),
                   design_omegas=p.frequencies_rad_s, n_random=2, n_freq=60, loop=st.loop).to_json()
        hi = v["discrete"]["frequency_range_rad_s"][1]       # the sampled grid stops below Nyquist
        assert 0.6 * math.pi * rate < hi < math.pi * rate
    st = parse_study(edited("loop.prewarp_rad_s", 30.0))
    assert float(build_stacks(st)[0]["qft_fuzzy"].attitude.prewarp_rad_s) == 30.0


def test_attitude_controller_default_is_the_verified_loop():
    from qftjax.loop import SampledLoop
    from sims.controllers.qft_attitude import QFTAttitudeController
    assert QFTAttitudeController.from_design().filter_mode == SampledLoop().filter_mode == "derivative"
    assert QFTAttitudeController.from_config().filter_mode == "derivative"


def test_tracking_envelope_from_typed_specs(paper):
    from sims.scenarios import tracking_envelope
    (tu_n, tu_d), (tl_n, tl_d) = tracking_envelope(paper.problem.specs)
    np.testing.assert_allclose(tu_n, [20 / 3, 64.0]) and np.testing.assert_allclose(tl_d, [1, 17, 80, 100])
    raw = paper_raw()
    raw["specs"][2]["upper"] = {"num": [5.0, 30.0], "den": [1, 9, 30]}
    np.testing.assert_allclose(tracking_envelope(parse_study(raw).problem.specs)[0][0], [5.0, 30.0])


def test_tuner_options_carry_verification_and_loop(paper):
    from optimize.qft_tuner import options_from_config
    raw = edited("verification.seed", 7)
    raw["verification"]["n_frequencies"] = 123
    raw["verification"]["step_time_s"] = 2.5
    p = parse_study(raw).problem
    _, opts = options_from_config(p)
    assert opts.verification == p.verification and opts.verification.seed == 7
    assert opts.discrete is p.loop
    cont = load_study("paper_input_disturbance").problem
    assert cont.loop is None and options_from_config(cont)[1].discrete is None


def test_textbook_configs_load_without_the_simulator():
    for name in ("textbook_integrator", "textbook_wide_gain", "textbook_lightly_damped"):
        cfg = load_config(name)
        assert cfg.loop is None and cfg.sha256 and cfg.text
    with pytest.raises(QFTInputError) as e:
        load_config("paper")                                 # the quadrotor lives in sims/configs
    assert e.value.field == "config name"


def test_config_check_validates_every_section(tmp_path, capsys):
    assert main(["config", "check", "paper"]) == 0
    assert "OK" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER_TEXT.replace("[scenarios.square]", "[scenarios.sqaure]"))
    assert main(["config", "check", str(bad)]) == 2
    captured = capsys.readouterr()
    assert "scenarios.sqaure" in captured.err and "square" in captured.err and "OK" not in captured.out
    bad.write_text(PAPER_TEXT.replace("omega_max = 838.0", "omega_max = -838.0"))
    assert main(["config", "check", str(bad)]) == 2
    assert "vehicle.omega_max" in capsys.readouterr().err


def test_config_list_and_show_cover_both_preset_folders(capsys):
    assert main(["config", "list"]) == 0
    names = capsys.readouterr().out.split()
    assert {"paper", "paper_input_disturbance", "textbook_integrator"} <= set(names)
    assert main(["config", "show", "paper"]) == 0
    text = capsys.readouterr().out
    assert "[vehicle]" in text and "[loop]" in text and "[plant]" not in text
    assert load_study("paper").sha256 and parse_study(tomllib.loads(text), text=text).sha256 == load_study("paper").sha256
