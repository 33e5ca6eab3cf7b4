"""Navigation wired into the rollout: disabled = the rollout without a navigation model, enabled =
the position loop flies on the estimate (a GPS bias moves the true vehicle, not the estimate),
gradients vs finite differences."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.controllers import arducopter as ac
from sims.controllers.simple_pid import PIDAttitude, PIDPosition
from sims.environment.disturbances import Disturbance
from sims.environment.wind import WindConfig, make_wind_cases
from sims.navigation import NavigationConfig
from sims.rng import key_words, normals
from sims.rollout import ControllerStack, SimConfig, reference_table, rollout, simulate
from sims.trajectory import TrajectoryBuilder, constant_reference
from sims.vehicle.params import VehicleConfig
from qftjax.errors import QFTInputError

def _nav_off_case(**kw):
    cfg = SimConfig(duration_s=0.6, dtype="float64", record_every=1)
    p = VehicleConfig().sample_params(2, seed=0, dtype=jnp.float64)
    w = make_wind_cases(WindConfig(), 2, cfg.dt_att, seed=1, dtype=jnp.float64)
    tr = TrajectoryBuilder((0.0, 0.0, 5.0)).hold(0.1).move_to((0.5, 0.2, 5.1), 1.5, 2.5) \
        .build(jnp.float64)
    pos, att = ac.from_config(ac.ArduCopterConfig())
    r = simulate(p, w, ControllerStack(pos, att), tr, None, cfg, key=jax.random.key(5), **kw)
    return r, dict(pos_mae_m=r.metrics["pos_mae_m"], att_mae_rad=r.metrics["att_mae_rad"],
                   final_pos=jnp.stack(r.final_state.pos, -1), euler_end=r.series["euler"][:, -1])


def test_navigation_disabled_is_the_rollout_without_navigation():
    """``enabled = false`` flies exactly the rollout without a navigation model (true state plus
    the [sensors] white noise), and neither records an estimate."""
    r0, a = _nav_off_case(navigation=None)
    r1, b = _nav_off_case(navigation=NavigationConfig(enabled=False))
    r2, c = _nav_off_case(navigation=NavigationConfig(enabled=True))
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)
    assert "est_pos" not in r0.series and "est_pos" not in r1.series and "est_pos" in r2.series
    assert np.max(np.abs(np.asarray(c["final_pos"]) - np.asarray(a["final_pos"]))) > 1e-4   # it does act


NAV_CFG = SimConfig(duration_s=4.0, dtype="float64", sensor_noise=False, turbulence=False,
                    record_every=10)
BIAS = 2.0


def _nav_bias_only():
    """Only a (near-constant) GPS position bias, every other navigation error tiny."""
    return NavigationConfig(enabled=True, gps_h_noise_m=1e-3, gps_v_noise_m=1e-3,
                            gps_vel_noise_m_s=1e-3, gps_bias_h_m=BIAS, gps_bias_v_m=1e-3,
                            gps_bias_tau_s=1e7, baro_noise_m=1e-3, baro_bias_m=0.0,
                            accel_noise_m_s2=1e-4, accel_bias_m_s2=0.0, init_pos_sigma_m=1.0,
                            init_vel_sigma_m_s=0.1)


def test_position_loop_flies_on_the_estimate():
    """With a GPS bias b the estimate follows the reference and the true vehicle sits at
    ref - b (horizontal): the controller reads the estimate, not the truth."""
    p = VehicleConfig().sample_params(2, seed=0, dtype=jnp.float64)
    w = make_wind_cases(WindConfig(mean_speed_kmh=0.0, mean_speed_spread_kmh=0.0, turbulence="none"),
                        2, NAV_CFG.dt_att, dtype=jnp.float64)
    ref = constant_reference((0.0, 0.0, 5.0), dtype=jnp.float64)
    key = jax.random.key(2)
    r = simulate(p, w, ControllerStack(PIDPosition(), PIDAttitude()), ref, None, NAV_CFG, key=key,
                 navigation=_nav_bias_only())
    ser = r.series
    assert set(ser) >= {"est_pos", "pos"}
    for i in range(2):    # the initial biases the rollout draws (stream 4 at counter 0)
        n0 = normals(key_words(jax.random.fold_in(key, i)), 0, 4, 7, jnp.float64)
        bias = BIAS * np.array([float(n0[0]), float(n0[1])])
        assert np.linalg.norm(bias) > 0.3          # the check below can fail
        true_end = np.asarray(ser["pos"][i, -1, :2])
        est_end = np.asarray(ser["est_pos"][i, -1, :2])
        nb = np.linalg.norm(bias)
        # the estimate carries the GPS bias (the filter cannot see it) ...
        np.testing.assert_allclose(est_end - true_end, bias, atol=0.25 * nb)
        # ... and the loop drives the estimate, not the truth, to the reference
        assert np.linalg.norm(est_end) < 0.25 * nb
        assert -true_end @ bias / nb ** 2 > 0.6


@pytest.mark.slow
def test_gradient_with_navigation_matches_finite_differences():
    cfg = SimConfig(duration_s=0.3, dtype="float64", turbulence=False)
    p = VehicleConfig().sample_params(1, seed=0, dtype=jnp.float64)
    w = make_wind_cases(WindConfig(turbulence="none"), 1, cfg.dt_att, dtype=jnp.float64)
    tab = reference_table(TrajectoryBuilder((0, 0, 5)).move_to((1, 0, 5), 1.5, 2.5)
                          .build(jnp.float64), cfg)
    nav = NavigationConfig(enabled=True)

    def loss(kp):
        st = ControllerStack(dataclasses.replace(PIDPosition(), kp_xy=kp), PIDAttitude())
        r = rollout(p, w, st, tab, Disturbance(), cfg, jax.random.key(0), navigation=nav)
        return jnp.sum(r.metrics["pos_mse_m2"]) + jnp.sum(r.metrics["att_mse_rad2"])
    kp0 = float(PIDPosition().kp_xy)
    g = jax.jit(jax.grad(loss))(kp0)
    f = jax.jit(loss)
    h = 1e-5
    fd = (f(kp0 + h) - f(kp0 - h)) / (2 * h)
    assert np.isfinite(float(g)) and abs(float(g)) > 1e-8
    assert float(g) == pytest.approx(float(fd), rel=1e-4)


def test_navigation_rate_must_equal_position_rate():
    p = VehicleConfig().sample_params(1, seed=0, dtype=jnp.float64)
    w = make_wind_cases(WindConfig(), 1, NAV_CFG.dt_att, dtype=jnp.float64)
    ref = constant_reference((0.0, 0.0, 5.0), dtype=jnp.float64)
    with pytest.raises(QFTInputError, match="navigation.rate_hz"):
        simulate(p, w, ControllerStack(PIDPosition(), PIDAttitude()), ref, None, NAV_CFG,
                 navigation=NavigationConfig(enabled=True, rate_hz=50.0, gps_rate_hz=5.0,
                                             baro_rate_hz=10.0))
