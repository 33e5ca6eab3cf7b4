"""Navigation model: convergence, Riccati steady state, error statistics, Gauss–Markov biases,
gradients, validation."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from qftjax.errors import QFTInputError
from sims import navigation as nav

DT = 0.01


def _run(model, n_ticks, v0=(1.5, 0.5, 0.2), a_amp=0.0, w=0.7, key=None, batch=None,
         x0_err=(0.0, 0.0), record=("err",)):
    """Scan the estimator along a truth trajectory (p, v integrated exactly with the
    piecewise-constant acceleration it is fed). Returns dict of recorded (T, ...) arrays."""
    v0 = jnp.asarray(v0, jnp.float64)
    p0 = jnp.array([0.0, 0.0, 5.0])
    dirn = v0 / jnp.maximum(jnp.linalg.norm(v0), 1e-12)

    def one(k_run):
        n_init = (jnp.zeros(nav.N_INIT_NORMALS) if key is None else
                  jax.random.normal(jax.random.fold_in(key, 10 ** 6 + k_run), (nav.N_INIT_NORMALS,)))
        s = nav.init(model, p0 + x0_err[0], v0 + x0_err[1], n_init)

        def body(c, k):
            s, p, v = c
            a = a_amp * jnp.sin(w * k * DT) * dirn
            z = (jnp.zeros(nav.N_NORMALS) if key is None else
                 jax.random.normal(jax.random.fold_in(jax.random.fold_in(key, k_run), k),
                                   (nav.N_NORMALS,)))
            (pe, ve, _), s = nav.step(model, s, p, v, a, z)
            out = dict(err=jnp.stack([pe - p, ve - v]), gps_bias=s.gps_bias, P=s.P,
                       acc_bias=s.acc_bias)
            return (s, p + v * DT + 0.5 * a * DT ** 2, v + a * DT), {r: out[r] for r in record}
        _, ys = jax.lax.scan(body, (s, p0, v0), jnp.arange(n_ticks))
        return ys
    if batch is None:
        return one(0)
    return jax.vmap(one)(jnp.arange(batch))


def _model(**kw):
    return dataclasses.replace(nav.NavigationConfig(), **kw).validate().build(jnp.float64)


def test_noise_free_estimate_converges_to_truth():
    m = _model()
    ys = jax.jit(lambda m: _run(m, 4000, a_amp=1.0, x0_err=(2.0, 0.5)))(m)
    err = np.asarray(ys["err"])              # (T, 2, 3)
    assert np.abs(err[0]).max() > 0.1         # it did start off (the first GPS fix halves it)
    assert np.abs(err[-100:]).max() < 1e-3


def _periodic_covariance(F, Q, schedule, period, n_periods=4000):
    """Riccati recursion (NumPy, joint updates) over a periodic measurement schedule
    ``schedule(m) -> (H, R)`` (or None); returns the posterior P at each tick of a period."""
    P = np.diag([1.0, 0.25, 0.0025])
    out = []
    for it in range(n_periods):
        for mt in range(period):
            if it or mt:
                P = F @ P @ F.T + Q
            hr = schedule(mt)
            if hr is not None:
                H, R = hr
                S = H @ P @ H.T + R
                K = P @ H.T @ np.linalg.inv(S)
                P = (np.eye(3) - K @ H) @ P
            if it == n_periods - 1:
                out.append(P.copy())
    return np.array(out)


@pytest.mark.parametrize("gps_rate", [100.0, 5.0])
def test_steady_state_matches_dare(gps_rate):
    """Horizontal axis: the filter's converged covariance and gain equal the DARE solution of
    the per-axis model (lifted over the GPS period when GPS is slower than the filter)."""
    m = _model(gps_rate_hz=gps_rate)
    n = m.gps_every
    ys = jax.jit(lambda m: _run(m, 60000, record=("P",)))(m)
    P_post = np.asarray(ys["P"])[-n, 0]      # x axis, at the last GPS tick
    F, Q = (np.asarray(a) for a in nav.axis_model(m))
    r_pos, r_vel, _ = (np.asarray(a) for a in nav.measurement_variances(m))
    H = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    R = np.diag([r_pos[0], r_vel])
    Fn, Qn = np.eye(3), np.zeros((3, 3))
    for _ in range(n):                       # lifted n-step model
        Fn, Qn = F @ Fn, F @ Qn @ F.T + Q
    P_prior = solve_discrete_are(Fn.T, H.T, Qn, R)
    S = H @ P_prior @ H.T + R
    K = P_prior @ H.T @ np.linalg.inv(S)
    P_dare = P_prior - K @ H @ P_prior
    np.testing.assert_allclose(P_post, P_dare, rtol=1e-6, atol=1e-12)
    # gain: from the filter's own prior (its posterior a period earlier, propagated)
    Pp = np.asarray(ys["P"])[-2 * n, 0]
    for _ in range(n):
        Pp = F @ Pp @ F.T + Q
    K_f = Pp @ H.T @ np.linalg.inv(H @ Pp @ H.T + R)
    np.testing.assert_allclose(K_f, K, rtol=1e-6, atol=1e-12)


def test_error_rms_matches_steady_state_covariance():
    """Straight-line flight with white GPS errors (no GPS/baro bias: the matched model): the
    empirical RMS of the position and velocity errors over 128 runs × 40 s is within ±20 % of
    the analytic periodic steady-state covariance (x and z axes)."""
    m = _model(gps_bias_h_m=0.0, gps_bias_v_m=0.0, baro_bias_m=0.0)
    ys = jax.jit(lambda m: _run(m, 5000, key=jax.random.key(3), batch=128))(m)
    err = np.asarray(ys["err"])[:, 1000:]     # (B, T, 2, 3), after a 10 s burn-in
    F, Q = (np.asarray(a) for a in nav.axis_model(m))
    r_pos, r_vel, r_baro = (np.asarray(a) for a in nav.measurement_variances(m))
    ge, be = m.gps_every, m.baro_every

    def sched(axis):
        def s(mt):
            H, R = [], []
            if mt % ge == 0:
                H += [[1.0, 0, 0], [0, 1.0, 0]]
                R += [r_pos[axis], r_vel]
            if axis == 2 and mt % be == 0:
                H.append([1.0, 0, 0])
                R.append(r_baro)
            return (np.array(H), np.diag(R)) if H else None
        return s
    period = ge
    for axis in (0, 2):
        Ps = _periodic_covariance(F, Q, sched(axis), period, n_periods=300)
        # estimator tick k has phase k % period; the run starts at phase 0
        phase = (np.arange(1000, 5000) % period)
        var_p = Ps[phase, 0, 0].mean()
        var_v = Ps[phase, 1, 1].mean()
        rms_p = math.sqrt(np.mean(err[:, :, 0, axis] ** 2))
        rms_v = math.sqrt(np.mean(err[:, :, 1, axis] ** 2))
        assert rms_p == pytest.approx(math.sqrt(var_p), rel=0.2), axis
        assert rms_v == pytest.approx(math.sqrt(var_v), rel=0.2), axis
        # and the prediction is not trivially loose: the filter beats the raw GPS
        assert rms_p < math.sqrt(r_pos[axis])


def test_gauss_markov_bias_statistics():
    """GPS bias: stationary σ and autocorrelation exp(-lag/τ) (τ = 1 s to keep the run short)."""
    tau, sig = 1.0, 0.5
    m = _model(gps_bias_tau_s=tau, gps_bias_h_m=sig, gps_bias_v_m=2 * sig)
    ys = jax.jit(lambda m: _run(m, 10000, key=jax.random.key(7), batch=64,
                                record=("gps_bias",)))(m)
    b = np.asarray(ys["gps_bias"])            # (B, T, 3)
    x = b[:, :, 0]
    assert x.std() == pytest.approx(sig, rel=0.05)
    assert b[:, :, 2].std() == pytest.approx(2 * sig, rel=0.05)
    for lag_s in (0.5, 1.0, 2.0):
        L = int(round(lag_s / DT))
        rho = np.mean(x[:, L:] * x[:, :-L]) / np.mean(x ** 2)
        assert rho == pytest.approx(math.exp(-lag_s / tau), abs=0.04), lag_s


def test_accel_bias_is_estimated():
    """A constant-ish accelerometer bias is learned by the filter (long correlation time)."""
    m = _model(accel_bias_m_s2=0.2, accel_bias_tau_s=1e4)

    def run(m):
        s = nav.init(m, jnp.zeros(3), jnp.zeros(3), jnp.array([0, 0, 0, 0, 1.0, -1.0, 0.5]))

        def body(s, k):
            (_, _, _), s = nav.step(m, s, jnp.zeros(3), jnp.zeros(3), jnp.zeros(3),
                                    jnp.zeros(nav.N_NORMALS))
            return s, None
        s, _ = jax.lax.scan(body, s, jnp.arange(6000))
        return s
    s = jax.jit(run)(m)
    np.testing.assert_allclose(np.asarray(s.x[:, 2]), np.asarray(s.acc_bias), atol=2e-3)


def test_gradient_matches_finite_differences():
    key = jax.random.key(11)

    def loss(noise_h, speed):
        m = dataclasses.replace(_model(), gps_h_noise_m=noise_h)
        ys = _run(m, 150, v0=(speed, 0.3, 0.0), a_amp=0.5, key=key)
        return jnp.sum(ys["err"] ** 2)
    f = jax.jit(loss)
    g = jax.jit(jax.grad(loss, argnums=(0, 1)))(0.3, 1.5)
    assert all(np.isfinite(float(x)) for x in g)
    h = 1e-5
    fd0 = (f(0.3 + h, 1.5) - f(0.3 - h, 1.5)) / (2 * h)
    fd1 = (f(0.3, 1.5 + h) - f(0.3, 1.5 - h)) / (2 * h)
    assert float(g[0]) == pytest.approx(float(fd0), rel=1e-5)
    assert float(g[1]) == pytest.approx(float(fd1), rel=1e-5, abs=1e-9)
    assert abs(float(g[0])) > 1e-6


def test_validation():
    with pytest.raises(QFTInputError, match="navigation.gps_rate_hz"):
        nav.NavigationConfig.from_dict({"gps_rate_hz": 7.0})
    with pytest.raises(QFTInputError, match="navigation.gps_h_nois"):
        nav.NavigationConfig.from_dict({"gps_h_nois": 1.0})
    with pytest.raises(QFTInputError, match="navigation.baro_noise_m"):
        nav.NavigationConfig.from_dict({"baro_noise_m": -1.0})
    with pytest.raises(QFTInputError, match="navigation.gps_vel_noise_m_s"):
        nav.NavigationConfig.from_dict({"gps_vel_noise_m_s": 0.0})
    cfg = nav.NavigationConfig.from_dict({"gps_rate_hz": 10.0})
    assert cfg.build().gps_every == 10
