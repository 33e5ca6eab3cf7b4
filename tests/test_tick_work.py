"""Per-tick work of the rollout (issue 23 item 3): the navigation covariance and gains run once for
the batch (a schedule before the scan) and the GPS/baro updates only on their ticks, a series is
recorded at its rate inside the scan, wind terms a batch does not have are not traced, and
partial draws of a noise stream equal the matching slice of the whole draw."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from sims import navigation as nav
from sims.controllers.simple_pid import PIDAttitude, PIDPosition
from sims.environment.wind import WindConfig, WindFeatures, make_wind_cases, wind_at
from sims.navigation import NavigationConfig
from sims.rng import key_words, normals
from sims.rollout import ControllerStack, SimConfig, simulate
from sims.trajectory import TrajectoryBuilder
from sims.vehicle.params import VehicleConfig


def test_partial_draws_are_the_slice_of_the_whole_draw():
    kw = key_words(jax.random.key(3))
    full = np.asarray(normals(kw, 7, 3, nav.N_NORMALS, jnp.float64))
    tail = np.asarray(normals(kw, 7, 3, nav.N_NORMALS - 6, jnp.float64, start=6))
    head = np.asarray(normals(kw, 7, 3, 6, jnp.float64))
    np.testing.assert_array_equal(tail, full[6:])
    np.testing.assert_array_equal(head, full[:6])


def test_gain_schedule_is_the_covariance_of_step():
    """The batch's schedule (gain_schedule) is the covariance recursion step runs; its gains are
    zero on the ticks without the fix, and fix_schedule names the tick kinds."""
    m = dataclasses.replace(NavigationConfig(), gps_rate_hz=10.0, baro_rate_hz=25.0).validate() \
        .build(jnp.float64)
    n = 23
    K = np.asarray(nav.gain_schedule(m, n, jnp.float64))
    s = nav.init(m, jnp.zeros(3), jnp.zeros(3))
    for t in range(n):
        P_prev = s.P
        _, s = nav.step(m, s, jnp.ones(3), jnp.ones(3), jnp.zeros(3), jnp.zeros(nav.N_NORMALS))
        P, Kt = nav.covariance_step(m, P_prev, t)
        np.testing.assert_array_equal(np.asarray(P), np.asarray(s.P))
        np.testing.assert_allclose(K[t], np.asarray(Kt), rtol=1e-14, atol=0)
        gps, baro = t % 10 == 0, t % 4 == 0
        assert np.any(K[t, :, :2] != 0) == gps and np.any(K[t, 2, 2] != 0) == baro, t
    kinds, idx = nav.fix_schedule(m, n)
    assert kinds == ((True, True), (False, False), (False, True), (True, False))
    assert [kinds[i] for i in idx] == [(t % 10 == 0, t % 4 == 0) for t in range(n)]


def _flights(cfg, navigation=None, wind=WindConfig()):
    p = VehicleConfig().sample_params(2, seed=0, dtype=jnp.float64)
    w = make_wind_cases(wind, 2, cfg.dt_att, seed=1, dtype=jnp.float64)
    tr = TrajectoryBuilder((0.0, 0.0, 5.0)).hold(0.05).move_to((0.4, 0.2, 5.1), 1.0, 2.0) \
        .build(jnp.float64)
    return simulate(p, w, ControllerStack(PIDPosition(), PIDAttitude()), tr, None, cfg,
                    key=jax.random.key(4), navigation=navigation)


def test_series_recorded_at_its_rate_equal_every_tick_thinned():
    """record_every = 5 with segments of 10 ticks (recorded inside the scan) and record_every = 4
    (does not divide the segment: recorded every tick, thinned) give the rows of record_every =
    1 and the same flight."""
    cfg = SimConfig(duration_s=0.3, dtype="float64", remat_segment_s=0.1, record_every=1)
    navc = NavigationConfig(enabled=True)
    r1 = _flights(cfg, navc)
    for k in (5, 4):
        rk = _flights(dataclasses.replace(cfg, record_every=k), navc)
        assert set(rk.series) == set(r1.series)
        for name, a in r1.series.items():
            b = np.asarray(rk.series[name])
            assert b.shape[1] == cfg.n_pos // k, (k, name)
            np.testing.assert_array_equal(b, np.asarray(a)[:, k - 1::k], err_msg=f"{k} {name}")
        for a, b in zip(jax.tree_util.tree_leaves(r1.final_state),
                        jax.tree_util.tree_leaves(rk.final_state)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_wind_terms_a_batch_lacks_are_left_out_exactly():
    c = make_wind_cases(WindConfig(), 3, 0.0025, dtype=jnp.float64)
    assert WindFeatures.of(c) == WindFeatures(shear=False, gust=False, series=False)
    g = make_wind_cases(WindConfig(shear_exponent=0.2, gust_amplitude_m_s=(1.0, 0.0, 0.0)), 3, 0.0025,
                        dtype=jnp.float64, series=(np.array([0.0, 1.0]), np.ones((2, 3))))
    assert WindFeatures.of(g) == WindFeatures()
    assert jax.jit(lambda c: jnp.asarray(WindFeatures.of(c).gust))(c)     # traced: all on
    x = tuple(jnp.asarray(c.x0[:, i]) for i in range(5))
    one = lambda cs, f: jax.vmap(lambda ci, xi: jnp.stack(wind_at(ci, xi, 0.7, 3.0, features=f)))(  # noqa: E731
        cs, jnp.stack(x, -1))
    np.testing.assert_array_equal(np.asarray(one(c, WindFeatures.of(c))), np.asarray(one(c, None)))
