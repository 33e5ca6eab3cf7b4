"""The JAX-free config layer: every section's typed value lives in a module without JAX (the old
import locations re-export the same objects), a validated study (:class:`sims.study.StudyRecord`,
what ``qftjax config check`` reads) carries :class:`StudyConfig`'s fields and builds it, and the
case lengths the check sizes the ``[tuning]`` batches with are the built scenario cases'."""
from __future__ import annotations

import importlib
from dataclasses import fields

import numpy as np
import pytest

from sims.scenario_settings import case_durations
from sims.scenarios import scenario_cases, scenario_settings
from sims.study import StudyConfig, StudyRecord, check_study, load_study

# (where a name was defined, the JAX-free module it lives in now)
MOVED = [
    ("sims.rollout", "SimConfig", "sims.sim_config"),
    ("sims.navigation", "NavigationConfig", "sims.navigation_config"),
    ("sims.sensors", "SensorConfig", "sims.sensor_config"),
    ("sims.environment.wind", "WindConfig", "sims.environment.wind_config"),
    ("sims.environment.wind", "INTENSITY_W20_KT", "sims.environment.wind_config"),
    ("sims.controllers.arducopter", "ArduCopterConfig", "sims.controllers.arducopter_config"),
    ("sims.controllers.ardu_params", "ArduCopterParams", "sims.controllers.arducopter_config"),
    ("sims.controllers.ardu_params", "parse_param_text", "sims.controllers.arducopter_config"),
    ("sims.controllers.ardu_params", "PRESETS", "sims.controllers.arducopter_config"),
    ("sims.controllers.fuzzy_position", "FuzzyPositionConfig", "sims.controllers.fuzzy_config"),
    ("sims.controllers.fuzzy_position", "FuzzyAxisConfig", "sims.controllers.fuzzy_config"),
    ("sims.controllers.qft_attitude", "AttitudeConfig", "sims.controllers.attitude_config"),
    ("sims.vehicle.params", "VehicleConfig", "sims.vehicle.vehicle_config"),
    ("sims.vehicle.params", "GRAVITY", "sims.vehicle.vehicle_config"),
    ("sims.vehicle.params", "RECON_VEHICLE", "sims.vehicle.vehicle_config"),
    ("sims.scenarios", "scenario_settings", "sims.scenario_settings"),
    ("sims.scenarios", "ScenarioSettings", "sims.scenario_settings"),
    ("sims.scenarios", "DEFAULTS", "sims.scenario_settings"),
    ("sims.scurve", "leg_segments", "sims.scurve_plan"),
    ("sims.trajectory", "square_waypoints", "sims.scurve_plan"),
    ("optimize.joint.flights", "CASES", "optimize.joint.config"),
    ("qftjax.fuzzy", "validate_rules", "qftjax.fuzzy_rules"),
    ("qftjax.fuzzy", "LABELS", "qftjax.fuzzy_rules"),
    ("qftjax.specs", "SPEC_KINDS", "qftjax.spec_records"),
    ("qftjax.config.problem", "VerificationConfig", "qftjax.config.validate"),
    ("qftjax.config.problem", "parse_loop", "qftjax.config.validate"),
    ("qftjax.config", "TemplateConfig", "qftjax.config.validate"),
    ("qftjax.verify", "STEP_TOL", "qftjax.linear.timeresp"),
]


@pytest.mark.parametrize("old,name,new", MOVED, ids=[f"{o}.{n}" for o, n, _ in MOVED])
def test_old_import_locations_re_export_the_same_object(old, name, new):
    assert getattr(importlib.import_module(old), name) is getattr(importlib.import_module(new), name)


def test_study_record_has_the_study_config_fields():
    assert [f.name for f in fields(StudyRecord)] == [f.name for f in fields(StudyConfig)]


@pytest.mark.parametrize("name", ["paper", "paper_input_disturbance", "textbook_integrator"])
def test_the_checked_record_builds_the_loaded_study(name):
    rec, st = check_study(name), load_study(name)
    built = rec.build()
    for f in fields(StudyConfig):
        if f.name != "problem":
            assert getattr(built, f.name) == getattr(st, f.name), f.name
    p, q, r = built.problem, st.problem, rec.problem
    assert p.name == q.name == r.name and p.sha256 == q.sha256 == r.sha256 == rec.sha256
    np.testing.assert_array_equal(p.frequencies_rad_s, q.frequencies_rad_s)
    assert [s.name for s in p.specs] == [s.name for s in q.specs] == [s.name for s in r.specs]
    assert p.plant.box.names == q.plant.box.names == r.plant.box.names
    for a, b, c in ((p.controller, q.controller, r.controller), (p.prefilter, q.prefilter, r.prefilter)):
        assert (a is None) == (b is None) == (c is None)
        if a is not None:
            np.testing.assert_array_equal(np.asarray(a.num), np.asarray(b.num))
            np.testing.assert_array_equal(np.asarray(a.den), c.den)
    samples = q.template_samples()
    np.testing.assert_array_equal(np.asarray(p.plant.tf(samples).den), np.asarray(q.plant.tf(samples).den))


DURATION_CASES = [
    ("step", None), ("step", {"amplitudes_deg": [3.0, -7.5, 10.0, 20.0, 30.0], "step_s": 1.7, "lead_s": 0.3}),
    ("disturbance", None), ("disturbance", {"modes": ["hover"], "duration_s": 4.5}),
    ("hover", None), ("hover", {"duration_s": 7.25}),
    ("square", None), ("square", {"corner": "stop"}),
    ("square", {"speed_m_s": 2.5, "accel_m_s2": 1.0, "jerk_m_s3": 2.0, "radius_m": 0.0, "start_hold_s": 0.5,
                "end_hold_s": 1.25, "side_m": 12.0}),
]


@pytest.mark.parametrize("name,table", DURATION_CASES, ids=[f"{n}-{i}" for i, (n, _) in enumerate(DURATION_CASES)])
def test_case_durations_are_the_scenario_cases(name, table):
    s = scenario_settings(name, table)
    expected: dict = {}
    for c in scenario_cases(name, s):
        expected.setdefault(c.name, c.duration_s)
    assert case_durations(name, s) == expected
    assert case_durations(name, s.to_dict()) == expected
