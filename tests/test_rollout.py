"""Closed-loop rollout: RK4 vs solve_ivp (float64), vmap = loop, chunking, gradients vs finite
differences, remat, status codes, bad input."""
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal
import pytest
from scipy.integrate import solve_ivp

from sims.controllers.base import Observation
from sims.controllers.simple_pid import PIDAttitude, PIDPosition
from sims.environment.disturbances import Disturbance
from qftjax.errors import QFTInputError
from sims.vehicle import Env, euler_from_quat, make_params, mix, state_to_vec, vec_to_state
from sims.vehicle.dynamics import derivative
from sims.rollout import (STATUS_ATTITUDE, STATUS_NONFINITE, STATUS_OK, STATUS_SATURATED,
                            ControllerStack, SimConfig, cross, reference_table, rollout, simulate,
                            simulate_chunked)
from sims.trajectory import TrajectoryBuilder
from sims.environment.wind import WindConfig, make_wind_cases

F64 = jnp.float64
CFG = SimConfig(duration_s=0.5, dtype="float64", sensor_noise=False, turbulence=False,
                record_every=1)
NOWIND = WindConfig(turbulence="none", mean_speed_spread_kmh=0.0, mean_speed_kmh=10.0,
                    direction_deg=30.0)
TRAJ = TrajectoryBuilder((0.0, 0.0, 5.0)).move_to((1.0, -0.5, 5.5), 3.0, 6.0).hold(5.0).build(F64)
CTRL = ControllerStack(PIDPosition(), PIDAttitude())


def _plants(n):
    rng = np.random.default_rng(3)
    return make_params({"mass": rng.uniform(1.4, 1.6, n), "iyy": rng.uniform(0.023, 0.035, n),
                        "tau_m": rng.uniform(0.02, 0.04, n)}, dtype=F64)


@pytest.fixture(scope="module")
def batch():
    p = _plants(3)
    w = make_wind_cases(NOWIND, 3, CFG.dt_att, dtype=F64)
    return p, w


@pytest.fixture(scope="module")
def result(batch):
    p, w = batch
    return simulate(p, w, CTRL, TRAJ, cfg=CFG)


def _reference_closed_loop(p, w, cfg):
    """Same closed loop, plant integrated tick by tick with solve_ivp (DOP853, rtol 1e-10)."""
    tab = reference_table(TRAJ, cfg)
    dt = cfg.dt_att
    wind = (w.mean_speed * jnp.cos(w.mean_dir), w.mean_speed * jnp.sin(w.mean_dir), 0.0 * w.mean_speed)
    env = Env(wind, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3)
    alpha = 1 - np.exp(-2 * np.pi * 20.0 * dt)
    # the IMU's gyro filter: a 20 Hz second-order Butterworth (bilinear with prewarp), from rest
    gb, ga = scipy.signal.butter(2, 20.0, fs=1 / dt)
    gyro_zi = np.zeros((3, 2))

    @jax.jit
    def ctrl_tick(y, rates, filt, pos_s, att_s, sp, k, do_pos):
        x = vec_to_state(y)
        eu = jnp.stack(euler_from_quat(x.quat))
        filt = filt + alpha * (eu - filt)
        obs = Observation(jnp.stack(x.pos), jnp.stack(x.vel), eu, rates, filt)
        ref = jax.tree_util.tree_map(lambda a: a[k], tab)
        sp2, pos_s2 = CTRL.position.step(pos_s, obs, ref, dt * cfg.ratio)
        sp = jax.tree_util.tree_map(lambda a, b: jnp.where(do_pos, a, b), sp2, sp)
        pos_s = jax.tree_util.tree_map(lambda a, b: jnp.where(do_pos, a, b), pos_s2, pos_s)
        tau, att_s = CTRL.attitude.step(att_s, obs, sp, dt)
        cmd, _ = mix(p, sp.thrust, (tau[0], tau[1], tau[2]))
        return filt, pos_s, att_s, sp, jnp.stack(cmd)

    f = jax.jit(lambda y, cmd: state_to_vec(derivative(p, vec_to_state(y), tuple(cmd), env)))
    from sims.vehicle import hover_state
    y = np.asarray(state_to_vec(hover_state(p, pos=(0.0, 0.0, 5.0), dtype=F64)))
    filt = jnp.zeros(3)
    pos_s, att_s, sp = CTRL.position.init(), CTRL.attitude.init(), None
    from sims.controllers.base import AttitudeSetpoint
    sp = AttitudeSetpoint(0.0, 0.0, 0.0, float(p.mass) * 9.80665)
    sp = jax.tree_util.tree_map(jnp.asarray, sp)
    for k in range(cfg.n_pos * cfg.ratio):
        rates = np.empty(3)
        for a in range(3):
            out, gyro_zi[a] = scipy.signal.lfilter(gb, ga, [y[10 + a]], zi=gyro_zi[a])
            rates[a] = out[0]
        filt, pos_s, att_s, sp, cmd = ctrl_tick(jnp.asarray(y), jnp.asarray(rates), filt, pos_s, att_s, sp, k,
                                                k % cfg.ratio == 0)
        sol = solve_ivp(lambda t, yy: np.asarray(f(jnp.asarray(yy), cmd)), (0, dt), y,
                        method="DOP853", rtol=1e-10, atol=1e-12)
        y = sol.y[:, -1]
        q = y[6:10]
        y[6:10] = q / np.linalg.norm(q)
    return y


def test_closed_loop_matches_solve_ivp(batch, result):
    p, w = batch
    i = 1
    y_ref = _reference_closed_loop(p.index(i), w.index(i), CFG)
    y = np.asarray(state_to_vec(result.final_state))[i]
    assert np.max(np.abs(y - y_ref) / (1 + np.abs(y_ref))) < 1e-7
    assert np.abs(y[:3] - [0.0, 0.0, 5.0]).max() > 0.05       # the vehicle really moved


def test_vmap_equals_loop_and_chunked_equals_batch(batch, result):
    p, w = batch
    # chunk_size 1 runs every sample on its own (a loop), one compilation
    rc = simulate_chunked(p, w, CTRL, TRAJ, cfg=replace(CFG, chunk_size=1))
    np.testing.assert_allclose(np.asarray(state_to_vec(rc.final_state)),
                               np.asarray(state_to_vec(result.final_state)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rc.metrics["pos_mae_m"], np.asarray(result.metrics["pos_mae_m"]),
                               rtol=1e-12)
    assert list(rc.status) == [STATUS_OK] * 3
    assert result.series["pos"].shape == (3, CFG.n_pos, 3)


def test_open_loop_gradient_matches_finite_differences():
    """d(final state)/d(mass, iyy, tau_m) through the RK4 integrator vs central differences."""
    from sims.vehicle import hover_state, integrate_tick

    def final(theta):
        p = make_params(dtype=F64, validate=False)
        p = replace(p, mass=theta[0], iyy=theta[1], tau_m=theta[2])
        x = hover_state(make_params(dtype=F64), dtype=F64)
        cmd = (560.0, 500.0, 530.0, 480.0)
        x = jax.lax.fori_loop(0, 40, lambda i, s: integrate_tick(p, s, cmd, Env.zero(F64), 0.0025, 1,
                                                                  unroll=False), x)
        return jnp.stack([x.pos[2], x.vel[0], x.omega[1], x.omega[2]])
    theta = jnp.array([1.5, 0.029, 0.03])
    J = jax.jit(jax.jacrev(final))(theta)     # reverse mode, as used for tuning
    f = jax.jit(final)
    for j, h in enumerate((1e-6, 1e-8, 1e-7)):
        e = jnp.zeros(3).at[j].set(h)
        fd = (f(theta + e) - f(theta - e)) / (2 * h)
        np.testing.assert_allclose(np.asarray(J[:, j]), np.asarray(fd), rtol=1e-5, atol=1e-9)


GCFG = replace(CFG, duration_s=0.3, record_every=0, pos_rate_hz=400.0, substeps=1)  # small graph


def _loss_fn(cfg):
    tab = reference_table(TRAJ, cfg)

    def loss(kp_xy, mass, p, w):
        ctrl = ControllerStack(replace(CTRL.position, kp_xy=kp_xy), CTRL.attitude)
        r = rollout(replace(p, mass=p.mass * mass), w, ctrl, tab, Disturbance(), cfg,
                    jax.random.key(0))
        return jnp.mean(r.metrics["pos_mse_m2"]) + jnp.mean(r.metrics["att_mse_rad2"])
    return loss


@pytest.mark.slow
def test_gradients_match_finite_differences_and_remat(batch):
    """Closed loop (controller gain and plant mass), with jax.checkpoint segments (~1-2 min)."""
    p, w = batch
    loss = jax.jit(_loss_fn(GCFG))
    g = jax.jit(jax.grad(_loss_fn(replace(GCFG, remat_segment_s=0.1)), argnums=(0, 1)))
    x0 = (jnp.asarray(1.2), jnp.asarray(1.0))
    ga = g(*x0, p, w)
    for j, h in ((0, 1e-5), (1, 1e-6)):
        xp = list(x0)
        xm = list(x0)
        xp[j] = xp[j] + h
        xm[j] = xm[j] - h
        fd = (loss(*xp, p, w) - loss(*xm, p, w)) / (2 * h)
        np.testing.assert_allclose(float(ga[j]), float(fd), rtol=1e-5)
        assert abs(float(ga[j])) > 0


class _NaNAttitude(PIDAttitude):
    def step(self, state, obs, sp, dt):
        tau, s = super().step(state, obs, sp, dt)
        return jnp.where(obs.pos[2] > 5.05, jnp.nan, tau), s


jax.tree_util.register_dataclass(_NaNAttitude)


def test_status_codes_and_frozen_state(batch):
    p, w = batch
    unstable = ControllerStack(PIDPosition(), PIDAttitude(kp=-60.0))
    r = simulate(p, w, unstable, TRAJ, cfg=CFG)
    assert list(np.asarray(r.status)) == [STATUS_ATTITUDE] * 3
    assert np.all(np.isfinite(np.asarray(r.metrics["att_mae_rad"])))
    assert np.all(np.asarray(r.fail_time_s) < CFG.duration_s)
    r = simulate(p, w, ControllerStack(PIDPosition(), _NaNAttitude()), TRAJ, cfg=CFG)
    assert list(np.asarray(r.status)) == [STATUS_NONFINITE] * 3
    assert np.all(np.isfinite(np.asarray(state_to_vec(r.final_state))))
    heavy = replace(p, omega_max=p.omega_max * 0 + 560.0)  # barely above hover: saturates in the climb
    r = simulate(heavy, w, CTRL, TRAJ, cfg=CFG)
    assert STATUS_SATURATED in list(np.asarray(r.status))


def test_cross_product():
    p = _plants(2)
    w = make_wind_cases(NOWIND, 3, CFG.dt_att, dtype=F64, mean_speed_m_s=np.array([1.0, 2.0, 3.0]))
    pc, wc = cross(p, w)
    assert pc.batch_size == 6 and wc.size == 6
    np.testing.assert_allclose(np.asarray(wc.mean_speed), [1, 2, 3, 1, 2, 3])
    np.testing.assert_allclose(np.asarray(pc.mass)[[0, 3]], np.asarray(p.mass))


def test_bad_sim_config_raises(batch):
    p, w = batch
    for kw, field in (({"substeps": 0}, "sim.substeps"), ({"pos_rate_hz": 150.0}, "sim.pos_rate_hz"),
                      ({"duration_s": 0.0123}, "sim.duration_s"), ({"dtype": "float16"}, "sim.dtype"),
                      ({"att_rate_hz": float("nan")}, "sim.att_rate_hz")):
        with pytest.raises(QFTInputError) as e:
            SimConfig(**kw).validate()
        assert e.value.field == field
    with pytest.raises(QFTInputError):
        SimConfig.from_dict({"rate": 3})
    with pytest.raises(QFTInputError):
        simulate(replace(p, mass=p.mass * jnp.nan), w, CTRL, TRAJ, cfg=CFG)
    with pytest.raises(QFTInputError):
        simulate(p, w.index(slice(0, 2)), CTRL, TRAJ, cfg=CFG)


@pytest.mark.slow
def test_sharded_simulate_equals_one_call(batch, monkeypatch):
    """Shards run concurrently on a thread pool (last one padded) give the same samples as one
    call, noise and turbulence included (per-sample counter-based draws)."""
    import sims.rollout.runner as ro
    p, w = batch
    wt = make_wind_cases(WindConfig(), 3, CFG.dt_att, dtype=F64)
    cfg = replace(CFG, duration_s=0.1, sensor_noise=True, turbulence=True, record_every=0)
    one = simulate(p, wt, CTRL, TRAJ, cfg=replace(cfg, workers=1), key=jax.random.key(5))
    monkeypatch.setattr(ro, "MIN_SHARD", 1)
    two = simulate(p, wt, CTRL, TRAJ, cfg=replace(cfg, workers=2), key=jax.random.key(5))
    np.testing.assert_allclose(np.asarray(state_to_vec(two.final_state)),
                               np.asarray(state_to_vec(one.final_state)), rtol=1e-12, atol=1e-12)
    assert np.asarray(two.status).shape == (3,)
    # the noise is really on: a different key gives a different trajectory
    other = simulate(p, wt, CTRL, TRAJ, cfg=replace(cfg, workers=1), key=jax.random.key(6))
    assert np.abs(np.asarray(state_to_vec(other.final_state))
                  - np.asarray(state_to_vec(one.final_state))).max() > 1e-6
