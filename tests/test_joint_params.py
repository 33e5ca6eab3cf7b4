"""optimize.joint: θ ↔ controllers ↔ config values, [tuning] validation, batch aggregation,
the optional position-loop integral path, the TOML patcher."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from optimize.joint import loss as ls
from optimize.joint import params as pm
from optimize.joint import report as rp
from optimize.joint.config import TuningConfig
from optimize.joint.train import position_with_integral
from optimize.structures import PAPER_CONTROLLER
from qftjax.errors import QFTInputError
from qftjax.config import parse_toml
from sims.controllers.base import Observation, Reference
from sims.controllers.fuzzy_position import FuzzyPositionConfig
from sims.scenarios import build_stacks
from sims.study import load_study, parse_study


@pytest.fixture(scope="module")
def setup():
    study = load_study("paper")
    q = build_stacks(study)[0]["qft_fuzzy"]
    C, F = study.problem.controller, study.problem.prefilter
    th, pf = pm.initial_theta(q.position, C, F, False)
    T = pm.JointTemplate(q.position, q.attitude, PAPER_CONTROLLER, pf, study.fuzzy.mass_kg, False)
    return study, q, th, T


def test_theta_reproduces_the_config_stack(setup):
    study, q, th, T = setup
    s = T.stack(th)
    for k in ("kp", "ki", "kd"):
        assert abs(float(getattr(s.attitude, k)) - float(getattr(q.attitude, k))) < 1e-12
    np.testing.assert_allclose(np.asarray(s.attitude.pf_num), np.asarray(q.attitude.pf_num), atol=1e-12)
    np.testing.assert_allclose(np.asarray(s.attitude.pf_den), np.asarray(q.attitude.pf_den), atol=1e-12)
    for a in pm.AXES:
        for leaf_s, leaf_q in zip(jax.tree_util.tree_leaves(getattr(s.position, a)),
                                  jax.tree_util.tree_leaves(getattr(q.position, a))):
            np.testing.assert_allclose(np.asarray(leaf_s), np.asarray(leaf_q), rtol=1e-12, atol=1e-12)


def test_config_values_and_toml_round_trip(setup):
    study, q, th, T = setup
    rng = np.random.default_rng(0)
    th2 = jax.tree_util.tree_map(lambda a: a + 0.2 * rng.standard_normal(np.shape(a)), th)
    text = rp.tuned_toml(study, th2, T)
    assert "[tuning]" not in text
    s2 = parse_study(parse_toml(text, "t.toml"), text=text, source="t.toml")
    want = T.position_controller(th2)
    got = s2.fuzzy.build(study.fuzzy.mass_kg)
    for a in pm.AXES:
        for lw, lg in zip(jax.tree_util.tree_leaves(getattr(want, a)), jax.tree_util.tree_leaves(getattr(got, a))):
            np.testing.assert_allclose(np.asarray(lg), np.asarray(lw), rtol=1e-9, atol=1e-12)
    C, F = pm.design_values(th2, T)
    np.testing.assert_allclose(np.asarray(s2.problem.controller.num, float), C.num, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(s2.problem.prefilter.den, float), F.den, rtol=1e-12)
    # the flown controller of the tuned config is θ's
    q2 = build_stacks(s2)[0]["qft_fuzzy"]
    a2 = T.attitude_controller(th2)
    for k in ("kp", "ki", "kd"):
        assert math.isclose(float(getattr(q2.attitude, k)), float(getattr(a2, k)), rel_tol=1e-10)


def test_tuning_config_validation():
    assert TuningConfig.from_dict(None).seeds == {"train": 1000, "validation": 2000, "test": 3000}
    t = TuningConfig.from_dict({"steps": 3, "seeds": {"train": 1, "validation": 2, "test": 3},
                                "weights": {"tilt": 0.5}, "position_integral": True})
    assert t.steps == 3 and t.seed_test == 3 and t.weights.tilt == 0.5 and t.position_integral
    with pytest.raises(QFTInputError, match="did you mean 'steps'"):
        TuningConfig.from_dict({"stepss": 3})
    with pytest.raises(QFTInputError, match="tuning.seeds"):
        TuningConfig.from_dict({"seeds": {"train": 1, "validation": 1, "test": 3}})
    with pytest.raises(QFTInputError, match="tuning.aggregation"):
        TuningConfig.from_dict({"aggregation": "max"})
    with pytest.raises(QFTInputError, match="tuning.weights.tilts"):
        TuningConfig.from_dict({"weights": {"tilts": 1.0}})


def test_aggregation_against_numpy():
    x = np.random.default_rng(1).standard_normal(13)
    srt = np.sort(x)[::-1]
    assert math.isclose(float(ls.aggregate(jnp.asarray(x), "mean")), x.mean(), rel_tol=1e-12)
    assert math.isclose(float(ls.aggregate(jnp.asarray(x), "worst_k", k=4)), srt[:4].mean(), rel_tol=1e-12)
    # CVaR_0.75 of 13 samples: mean of the ceil(0.25*13) = 4 largest
    assert math.isclose(float(ls.aggregate(jnp.asarray(x), "cvar", alpha=0.75)), srt[:4].mean(), rel_tol=1e-12)
    g = jax.grad(lambda v: ls.aggregate(v, "cvar", alpha=0.75))(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(g), np.where(x >= srt[3], 0.25, 0.0))


def _obs(pos):
    z = jnp.zeros(3)
    return Observation(pos=jnp.asarray(pos), vel=z, euler=z, rates=z, euler_filt=z)


def _ref(use_att=False):
    z = jnp.zeros(3)
    return Reference(pos=z, vel=z, acc=z, yaw=jnp.zeros(()), euler=z, use_attitude_ref=jnp.asarray(use_att))


def test_integral_path_ramps_and_clamps():
    cfg = FuzzyPositionConfig.from_dict({"x": {"integral_gain": 2.0, "integral_limit": 3.0},
                                         "z": {"integral_gain": 0.05}})
    c = cfg.build(1.5)
    base = FuzzyPositionConfig().build(1.5)
    st = c.init()
    obs, ref = _obs([-0.5, 0.0, 0.0]), _ref()       # error +0.5 m in x
    dt = 0.01
    pitch = []
    for k in range(300):
        sp, st = c.step(st, obs, ref, dt)
        pitch.append(float(sp.pitch))
    sp0, _ = base.step(base.init(), obs, ref, dt)
    # independent reference: u_i = min(ki·e·t, limit), ki = 2 deg/(m·s), limit 3 deg
    t = dt * np.arange(1, 301)
    want = float(sp0.pitch) + np.radians(np.minimum(2.0 * 0.5 * t, 3.0))
    np.testing.assert_allclose(pitch, want, atol=1e-9)
    # frozen in attitude-reference mode; no integral path by default
    st2 = c.step(st, obs, _ref(True), dt)[1]
    np.testing.assert_array_equal(np.asarray(st2.integ), np.asarray(st.integ))
    assert base.ki is None and base.init().integ is None


def test_integral_template_theta(setup):
    study, q, th, T = setup
    pos = position_with_integral(q.position, study.fuzzy, study.fuzzy.mass_kg)
    thi, pf = pm.initial_theta(pos, study.problem.controller, study.problem.prefilter, True, np.asarray(pos.ki))
    Ti = pm.JointTemplate(pos, q.attitude, PAPER_CONTROLLER, pf, study.fuzzy.mass_kg, True)
    np.testing.assert_allclose(np.asarray(Ti.position_controller(thi).ki), np.asarray(pos.ki), rtol=1e-12)
    vals = pm.fuzzy_axis_values(thi, Ti, "x", study.fuzzy.x)
    assert math.isclose(vals["integral_gain"], pm.DEFAULT_INTEGRAL_GAIN["x"], rel_tol=1e-12)


def test_integral_limit_default_is_the_worst_wind_lean():
    """[RECON] x/y clamp: 2 × atan(drag(v)/(m g)) at v = (15 + 5) km/h, m = 1.4 kg (box minimum);
    resolved from the study's own [vehicle] and [wind] where unset; explicit values kept."""
    from sims.controllers.fuzzy_config import DEFAULT_XY_INTEGRAL_LIMIT_DEG, wind_integral_limit_deg
    v = 20.0 / 3.6
    want = 2.0 * math.degrees(math.atan((0.10 * v + 0.03 * v * v) / (1.4 * 9.80665)))
    assert math.isclose(DEFAULT_XY_INTEGRAL_LIMIT_DEG, want, rel_tol=1e-12) and 12.0 < want < 12.5
    assert FuzzyPositionConfig().x.integral_limit == DEFAULT_XY_INTEGRAL_LIMIT_DEG
    assert FuzzyPositionConfig().z.integral_limit == 0.1
    study = load_study("paper")
    assert math.isclose(study.fuzzy.x.integral_limit, want, rel_tol=1e-12)
    assert math.isclose(study.fuzzy.y.integral_limit, want, rel_tol=1e-12) and study.fuzzy.z.integral_limit == 0.1
    text = study.text.replace("[fuzzy.x]\n", "[fuzzy.x]\nintegral_limit = 3.0\n", 1)
    text = text.replace("mean_speed_kmh = 15.0", "mean_speed_kmh = 30.0", 1)
    s2 = parse_study(parse_toml(text, "t.toml"), text=text, source="t.toml")
    assert s2.fuzzy.x.integral_limit == 3.0                      # set explicitly: kept
    assert math.isclose(s2.fuzzy.y.integral_limit, wind_integral_limit_deg(s2.vehicle, s2.wind), rel_tol=1e-12)
    assert s2.fuzzy.y.integral_limit > want                      # a stronger wind needs more lean


def test_tuned_integral_limit_theta(setup):
    study, q, th, T = setup
    pos = position_with_integral(q.position, study.fuzzy, study.fuzzy.mass_kg)
    thi, pf = pm.initial_theta(pos, study.problem.controller, study.problem.prefilter, True,
                               np.asarray(pos.ki), None, np.asarray(pos.i_limit))
    Ti = pm.JointTemplate(pos, q.attitude, PAPER_CONTROLLER, pf, study.fuzzy.mass_kg, True, False, True)
    np.testing.assert_allclose(np.asarray(Ti.position_controller(thi).i_limit), np.asarray(pos.i_limit), rtol=1e-12)
    thi["integral"]["log_i_limit"] = thi["integral"]["log_i_limit"] + math.log(2.0)
    np.testing.assert_allclose(np.asarray(Ti.position_controller(thi).i_limit), 2 * np.asarray(pos.i_limit),
                               rtol=1e-12)
    vals = pm.fuzzy_axis_values(thi, Ti, "y", study.fuzzy.y)
    assert math.isclose(vals["integral_limit"], 2 * study.fuzzy.y.integral_limit, rel_tol=1e-12)
    assert TuningConfig.from_dict({"position_integral": True, "tune_integral_limit": True}).tune_integral_limit
    with pytest.raises(QFTInputError, match="tuning.tune_integral_limit"):
        TuningConfig.from_dict({"tune_integral_limit": True})


def test_tuning_qft_option_is_validated():
    from optimize.joint.config import TuningConfig
    from qftjax.errors import QFTInputError
    assert TuningConfig.from_dict({}).qft == "tune"
    assert TuningConfig.from_dict({"qft": "fixed"}).qft == "fixed"
    import pytest
    with pytest.raises(QFTInputError, match="tuning.qft"):
        TuningConfig.from_dict({"qft": "frozen"})


def test_zero_gradients_leave_adam_parameters_unchanged():
    """qft = "fixed" zeroes the QFT gradients; the optimiser (clip + Adam) then leaves them exactly."""
    import jax.numpy as jnp
    import optax
    from optimize.joint.config import TuningConfig
    from optimize.joint.train import optimizer
    opt = optimizer(TuningConfig.from_dict({"steps": 5}))
    theta = {"fuzzy": jnp.array([0.3, -0.2]), "qft": jnp.array([1.0, 2.0, 3.0])}
    state = opt.init(theta)
    for k in range(5):
        g = {"fuzzy": jnp.array([1.0, -2.0]) * (k + 1), "qft": jnp.zeros(3)}
        up, state = opt.update(g, state, theta)
        theta = optax.apply_updates(theta, up)
    assert jnp.array_equal(theta["qft"], jnp.array([1.0, 2.0, 3.0]))
    assert not jnp.allclose(theta["fuzzy"], jnp.array([0.3, -0.2]))


def test_qft_modes_zero_exactly_the_kept_parts():
    """tune: flight gradients; prefilter: controller zeroed; fixed: both zeroed; the projection's
    free mask follows the same modes."""
    import jax.numpy as jnp
    from optimize.joint.config import TuningConfig
    from optimize.joint.train import qft_free_mask, qft_gradients
    flight = {"controller": jnp.array([1.0, 2.0, 3.0]), "prefilter": jnp.array([4.0, 5.0])}
    g = qft_gradients(flight, "tune")
    assert jnp.array_equal(g["controller"], flight["controller"])
    assert jnp.array_equal(g["prefilter"], flight["prefilter"])
    g = qft_gradients(flight, "prefilter")
    assert not jnp.any(g["controller"]) and jnp.array_equal(g["prefilter"], flight["prefilter"])
    g = qft_gradients(flight, "fixed")
    assert not jnp.any(g["controller"]) and not jnp.any(g["prefilter"])
    th = {"qft": flight}
    assert qft_free_mask(th, "tune").tolist() == [True] * 5
    assert qft_free_mask(th, "prefilter").tolist() == [False] * 3 + [True] * 2
    assert qft_free_mask(th, "fixed").tolist() == [False] * 5
    assert TuningConfig.from_dict({"qft": "prefilter"}).qft == "prefilter"
    assert TuningConfig.from_dict({"acceleration_feedforward": True}).acceleration_feedforward


def test_feedforward_template_theta(setup):
    """ff = 2·sigmoid(u) round-trips, reaches the flown controller and the exported config."""
    from dataclasses import replace as dc_replace
    import jax.numpy as jnp
    study, q, th, T = setup
    pos = dc_replace(q.position, ff=jnp.asarray([1.0, 0.7, 1.3]), ff_mass_kg=jnp.asarray(study.fuzzy.mass_kg))
    thf, pf = pm.initial_theta(pos, study.problem.controller, study.problem.prefilter, False,
                               feedforward_gains=np.asarray(pos.ff))
    Tf = pm.JointTemplate(pos, q.attitude, PAPER_CONTROLLER, pf, study.fuzzy.mass_kg, False, True)
    np.testing.assert_allclose(np.asarray(Tf.position_controller(thf).ff), [1.0, 0.7, 1.3], rtol=1e-9)
    assert math.isclose(pm.fuzzy_axis_values(thf, Tf, "y", study.fuzzy.y)["acceleration_feedforward"], 0.7,
                        rel_tol=1e-9)
    assert float(pm.ff_of(0.0)) == pm.DEFAULT_FEEDFORWARD


def test_requirements_compare_truth_and_estimate_against_arducopter():
    from optimize.joint.run import requirements
    m = lambda p, a, e: {"position_aad_m": p, "attitude_aad_deg": a, "position_aad_est_m": e,  # noqa: E731
                         "navigation_error_m": 0.68, "hanging_mass_peak_deg": 17.0, "attenuation_time_s": 1.2}
    r = requirements({"untuned": m(2.0, 0.4, 1.9), "tuned": m(0.75, 0.5, 0.12), "arducopter": m(0.7, 0.6, 0.13)}, True)
    assert r["position_30pct_below_untuned"] and math.isclose(r["position_aad_reduction_vs_untuned"], 0.625)
    assert r["position_below_arducopter"] is False and r["position_estimate_below_arducopter"] is True
    assert r["attitude_below_arducopter"] is True and r["navigation_error_m"] == 0.68
    r = requirements({"untuned": m(2.0, 0.4, None), "tuned": m(1.5, 0.5, None), "arducopter": m(0.7, 0.6, None)}, False)
    assert r["position_30pct_below_untuned"] is False and r["position_estimate_below_arducopter"] is None
    assert r["verifier_passed"] is False and r["recovery_le_1s"] is False
    assert r["every_iterate_within_qft_bounds"] is None
    r = requirements({"untuned": m(2.0, 0.4, 1.9), "tuned": m(0.75, 0.5, 0.12), "arducopter": m(0.7, 0.6, 0.13)}, True,
                     [{"min_qft_margin_db": 0.0}, {"min_qft_margin_db": 0.3}])
    assert r["every_iterate_within_qft_bounds"] is True
    r = requirements({"untuned": m(2.0, 0.4, 1.9), "tuned": m(0.75, 0.5, 0.12), "arducopter": m(0.7, 0.6, 0.13)}, True,
                     [{"min_qft_margin_db": 0.1}, {"min_qft_margin_db": -1e-3}])
    assert r["every_iterate_within_qft_bounds"] is False


def test_stop_reason_patience_and_budget():
    """Early stopping counts validations after the best verified one; the budget stops before a
    step that the mean step time says would overrun it."""
    from optimize.joint.config import TuningConfig
    from optimize.joint.train import stop_reason
    t = TuningConfig.from_dict({"patience": 2, "budget_s": 100.0})
    val = lambda *steps: [{"step": s} for s in steps]  # noqa: E731
    st = {"step": 8, "validation": val(0, 4, 8), "best": {"step": 4}}
    assert stop_reason(t, st, 10.0) is None                      # one validation after the best
    st = {"step": 12, "validation": val(0, 4, 8, 12), "best": {"step": 4}}
    assert "early stopping" in stop_reason(t, st, 10.0)
    st = {"step": 2, "validation": val(0), "best": None}
    assert stop_reason(t, st, 10.0) is None
    st = {"step": 9, "validation": val(0, 4, 8), "best": {"step": 8}}
    assert stop_reason(t, st, 89.0) is None and "budget" in stop_reason(t, st, 91.0)   # 10 s per step
    assert stop_reason(TuningConfig.from_dict({}), st, 1e9) is None
    import pytest
    from qftjax.errors import QFTInputError
    with pytest.raises(QFTInputError, match="tuning.budget_s"):
        TuningConfig.from_dict({"budget_s": -1})
    with pytest.raises(QFTInputError, match="tuning.patience"):
        TuningConfig.from_dict({"patience": -1})
