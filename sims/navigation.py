"""Navigation model: GPS, barometer and IMU sensor models and a per-axis linear Kalman filter.

Everything runs at the estimator (position-controller) rate, 100 Hz by default, one sample
unbatched (``jax.vmap`` at the edge), pure, differentiable (no Python control flow on traced
values). The caller passes :data:`N_NORMALS` standard normal draws per tick (as
:mod:`sims.rng` provides) and :data:`N_INIT_NORMALS` at :func:`init` (stationary initial biases).

Sensors (world frame, z up; every default [RECON], see :class:`NavigationConfig`):
  GPS     position = truth + bias + white (σ_h horizontal, σ_v vertical), velocity = truth +
          white (σ_vel), every ``round(rate_hz / gps_rate_hz)`` ticks; the bias is a first-order
          Gauss–Markov process per axis, b' = φ b + σ_b √(1-φ²) w, φ = exp(-dt/τ): stationary
          σ_b, autocorrelation exp(-|lag|/τ).
  baro    altitude = z + bias (Gauss–Markov) + white, every ``round(rate_hz / baro_rate_hz)`` ticks.
  IMU     acceleration (world frame, gravity removed) = truth + bias (Gauss–Markov) + white,
          every tick; it drives the filter prediction (attitude errors in the rotation of the
          specific force are not modelled).
Estimator (chosen over a complementary filter because its gains follow from the noise model and
its steady state is checkable against the Riccati equation): per axis, states (p, v, b_acc),
  predict  p += v·dt + ½(u - b)dt², v += (u - b)·dt, b ← φ_a b  (u: the previous tick's IMU)
           P ← F P Fᵀ + Q,  Q = G Gᵀ σ_acc² + diag(0, 0, σ_ba²(1-φ_a²)),  G = (½dt², dt, 0)
  update   sequential scalar updates with the GPS position (R = σ_h² or σ_v²) and velocity
           (σ_vel²) and, on z, the baro (σ_baro²), on their arrival ticks. The GPS and baro
           biases are not states (as in ArduPilot's EKF3, which treats GPS error as white); they
           show up as slowly varying estimate errors.
The covariance and the gains depend on the model and the tick only (noise levels, dt, the
GPS/baro schedule), not on the measurements: :func:`step` is :func:`covariance_step` (that half)
plus :func:`propagate` and :func:`fuse` (the mean, per sample). The batched simulator runs the
covariance half once before its scan (:func:`gain_schedule`) and traces each kind of tick's
updates separately (:func:`fix_schedule`), so a tick without a fix draws no GPS noise.
Not modelled: GPS latency (ArduPilot fuses delayed GPS on a delayed time horizon), outliers,
magnetometer, attitude estimation (the attitude loop keeps its own sensor model).
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

import jax
import jax.numpy as jnp
import numpy as np

from sims.navigation_config import NavigationConfig as NavigationConfig  # the [navigation] section (no JAX)

# normal draws per tick: GPS pos (3), GPS vel (3), GPS bias drive (3), baro (1), baro bias (1),
# accel white (3), accel bias drive (3)
_SLICES = dict(gps_pos=(0, 3), gps_vel=(3, 6), gps_bias=(6, 9), baro=(9, 10), baro_bias=(10, 11),
               acc=(11, 14), acc_bias=(14, 17))
N_NORMALS = 17
N_INIT_NORMALS = 7    # stationary initial biases: GPS (3), baro (1), accel (3)


@dataclass(frozen=True)
class NavigationModel:
    """Numeric navigation parameters (leaves) and the static tick structure (meta fields)."""

    gps_h_noise_m: jax.Array
    gps_v_noise_m: jax.Array
    gps_vel_noise_m_s: jax.Array
    gps_bias_h_m: jax.Array
    gps_bias_v_m: jax.Array
    gps_bias_tau_s: jax.Array
    baro_noise_m: jax.Array
    baro_bias_m: jax.Array
    baro_bias_tau_s: jax.Array
    accel_noise_m_s2: jax.Array
    accel_bias_m_s2: jax.Array
    accel_bias_tau_s: jax.Array
    init_pos_sigma_m: jax.Array
    init_vel_sigma_m_s: jax.Array
    dt: float = 0.01
    gps_every: int = 20
    baro_every: int = 5


# dt, gps_every, baro_every are static (hashable) metadata
jax.tree_util.register_dataclass(
    NavigationModel,
    data_fields=[f.name for f in fields(NavigationModel)
                 if f.name not in ("dt", "gps_every", "baro_every")],
    meta_fields=["dt", "gps_every", "baro_every"])


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class NavState:
    """Sensor-error states, filter mean/covariance and the tick counter."""

    gps_bias: jax.Array     # (3,) m
    baro_bias: jax.Array    # () m
    acc_bias: jax.Array     # (3,) m/s², true accelerometer bias
    imu: jax.Array          # (3,) last IMU sample (the next prediction's input), m/s²
    x: jax.Array            # (3, 3) per axis (p, v, b_acc)
    P: jax.Array | None     # (3, 3, 3) per-axis covariance (None in the batched rollout,
                            # which shares one: gain_schedule)
    tick: jax.Array         # () int32


def _phi(m: NavigationModel, tau):
    return jnp.exp(-m.dt / tau)


def _gm(b, phi, sigma, w):
    """One Gauss–Markov step with stationary σ."""
    return phi * b + sigma * jnp.sqrt(1.0 - phi ** 2) * w


def axis_model(m: NavigationModel):
    """Per-axis (F, Q) of the filter (3×3 each; identical for the three axes)."""
    dt = m.dt
    phi_a = _phi(m, m.accel_bias_tau_s)
    one, zero = jnp.ones_like(phi_a), jnp.zeros_like(phi_a)
    F = jnp.stack([jnp.stack([one, dt * one, -0.5 * dt ** 2 * one]),
                   jnp.stack([zero, one, -dt * one]),
                   jnp.stack([zero, zero, phi_a])])
    G = jnp.stack([0.5 * dt ** 2 * one, dt * one, zero])
    Q = jnp.outer(G, G) * m.accel_noise_m_s2 ** 2
    Q = Q.at[2, 2].add(m.accel_bias_m_s2 ** 2 * (1.0 - phi_a ** 2))
    return F, Q


def measurement_variances(m: NavigationModel):
    """Filter R: GPS position (3,), GPS velocity (), baro () variances."""
    rh = m.gps_h_noise_m ** 2 + m.gps_bias_h_m ** 2
    rv = m.gps_v_noise_m ** 2 + m.gps_bias_v_m ** 2
    return (jnp.stack([rh, rh, rv]), m.gps_vel_noise_m_s ** 2,
            m.baro_noise_m ** 2 + m.baro_bias_m ** 2)


def initial_covariance(m: NavigationModel, dtype=None):
    """P0 (3, 3, 3) = diag(σ_p0², σ_v0², σ_ba²) per axis (the same for every sample)."""
    P0 = jnp.diag(jnp.stack([m.init_pos_sigma_m ** 2, m.init_vel_sigma_m_s ** 2,
                             m.accel_bias_m_s2 ** 2]))
    return jnp.broadcast_to(P0 if dtype is None else P0.astype(dtype), (3, 3, 3))


def init(m: NavigationModel, pos0, vel0, normals=None) -> NavState:
    """Filter started at (pos0, vel0) with P0 = :func:`initial_covariance`; sensor biases drawn
    from their stationary laws with ``normals`` (N_INIT_NORMALS,) (None: zero biases)."""
    pos0 = jnp.asarray(pos0)
    dtype = jnp.result_type(pos0, m.gps_h_noise_m)
    n = jnp.zeros(N_INIT_NORMALS, dtype) if normals is None else jnp.asarray(normals, dtype)
    gb = jnp.stack([m.gps_bias_h_m, m.gps_bias_h_m, m.gps_bias_v_m]) * n[0:3]
    x = jnp.stack([pos0, jnp.asarray(vel0, dtype), jnp.zeros(3, dtype)], axis=1).astype(dtype)
    return NavState(gps_bias=gb, baro_bias=m.baro_bias_m * n[3], acc_bias=m.accel_bias_m_s2 * n[4:7],
                    imu=jnp.zeros(3, dtype), x=x, P=initial_covariance(m, dtype),
                    tick=jnp.zeros((), jnp.int32))


# ------------------------------------------------------------------ the shared (covariance) half
def fixes_at(m: NavigationModel, tick):
    """(GPS, baro) arrival flags of estimator tick ``tick`` (GPS at ticks 0, gps_every, …; baro
    likewise); Python bools for a Python int."""
    return tick % m.gps_every == 0, tick % m.baro_every == 0


def _cov_update(P, i, r, on):
    """Covariance update of one axis (P (3, 3)) with a measurement of state ``i`` and its gain
    (zero when ``on`` is false: no measurement, P unchanged)."""
    s = P[i, i] + r
    k = P[:, i] / s
    Pn = P - jnp.outer(k, P[i, :])
    Pn = 0.5 * (Pn + Pn.T)
    return jnp.where(on, Pn, P), jnp.where(on, k, jnp.zeros_like(k))


def covariance_step(m: NavigationModel, P, tick):
    """The covariance half of :func:`step`: P (3, 3, 3) after tick ``tick``'s prediction (none on
    tick 0) and its sequential scalar updates, and their Kalman gains K (3, 3, 3) indexed [axis,
    update (GPS position, GPS velocity, baro: z only), state], zero for an update that does not
    happen. Neither depends on the measurements: only on the model (noise levels, dt) and the
    tick's GPS/baro schedule, so every sample of a batch has the same P and K."""
    F, Q = axis_model(m)
    P = jnp.where(tick == 0, P, jnp.einsum("ij,ajk,lk->ail", F, P, F) + Q)
    gps_on, baro_on = fixes_at(m, tick)
    r_pos, r_vel, r_baro = measurement_variances(m)
    Ps, Ks = [], []
    for a in range(3):
        Pa, k_pos = _cov_update(P[a], 0, r_pos[a], gps_on)
        Pa, k_vel = _cov_update(Pa, 1, r_vel, gps_on)
        k_baro = jnp.zeros_like(k_pos)
        if a == 2:
            Pa, k_baro = _cov_update(Pa, 0, r_baro, baro_on)
        Ps.append(Pa)
        Ks.append(jnp.stack([k_pos, k_vel, k_baro]))
    return jnp.stack(Ps), jnp.stack(Ks)


def gain_schedule(m: NavigationModel, n_ticks: int, dtype=None):
    """K (n_ticks, 3, 3, 3) of :func:`covariance_step` over ticks 0 … n_ticks-1 from
    :func:`initial_covariance`: the covariance recursion run once for a whole batch."""
    def body(P, tick):
        return covariance_step(m, P, tick)
    return jax.lax.scan(body, initial_covariance(m, dtype), jnp.arange(n_ticks, dtype=jnp.int32))[1]


def fix_schedule(m: NavigationModel, n_ticks: int):
    """The (GPS, baro) arrival pairs that occur over ticks 0 … n_ticks-1 (first-occurrence order)
    and, per tick, the index of its pair (numpy int32 (n_ticks,)): a static branch table."""
    flags = [fixes_at(m, t) for t in range(n_ticks)]
    kinds = tuple(dict.fromkeys(flags))
    return kinds, np.asarray([kinds.index(f) for f in flags], np.int32)


# ------------------------------------------------------------------ the per-sample (mean) half
# the first N_GPS_NORMALS of a tick's N_NORMALS draws (GPS position and velocity white noise) are
# read only when a GPS fix arrives; the rest (bias drives, baro, accelerometer) every tick
N_GPS_NORMALS = 6
assert _SLICES["gps_pos"][0] == 0 and _SLICES["gps_vel"][1] == N_GPS_NORMALS


def _tick_draw(w_tick, name: str):
    a, b = _SLICES[name]
    return w_tick[a - N_GPS_NORMALS:b - N_GPS_NORMALS]


def propagate(m: NavigationModel, s: NavState, acc, w_tick) -> NavState:
    """The per-sample part of a tick before its fixes: the sensor error processes advance, the
    mean is predicted with the previous tick's IMU sample (not on tick 0: no sample yet), the IMU
    samples this tick (input of the next prediction); the tick counter advances. ``w_tick``: the
    tick's draws N_GPS_NORMALS … N_NORMALS-1. The covariance (``s.P``) is passed through."""
    dtype = s.x.dtype
    w_tick = jnp.asarray(w_tick, dtype)
    g = lambda k: _tick_draw(w_tick, k)  # noqa: E731
    F, _ = axis_model(m)
    gb_sig = jnp.stack([m.gps_bias_h_m, m.gps_bias_h_m, m.gps_bias_v_m])
    gps_bias = _gm(s.gps_bias, _phi(m, m.gps_bias_tau_s), gb_sig, g("gps_bias"))
    baro_bias = _gm(s.baro_bias, _phi(m, m.baro_bias_tau_s), m.baro_bias_m, g("baro_bias")[0])
    x_pred = jax.vmap(lambda xa, ua: F @ xa + jnp.stack([0.5 * m.dt ** 2, m.dt, 0.0]).astype(dtype) * ua
                      )(s.x, s.imu)
    x = jnp.where(s.tick == 0, s.x, x_pred)
    acc_bias = _gm(s.acc_bias, _phi(m, m.accel_bias_tau_s), m.accel_bias_m_s2, g("acc_bias"))
    imu = acc + s.acc_bias + m.accel_noise_m_s2 * g("acc")
    return NavState(gps_bias=gps_bias.astype(dtype), baro_bias=baro_bias.astype(dtype),
                    acc_bias=acc_bias.astype(dtype), imu=imu.astype(dtype), x=x.astype(dtype),
                    P=s.P, tick=s.tick + 1)


def _mean_update(x, k, i, y, on):
    """x (3,) + k (y - x[i]): an axis' mean after a measurement of state ``i`` with gain ``k``;
    ``on``: True (applied), or a traced flag (applied where true)."""
    xn = x + k * (y - x[i])
    return xn if on is True else jnp.where(on, xn, x)


def fuse(m: NavigationModel, s: NavState, K, pos, vel, w_tick, w_gps, gps, baro) -> NavState:
    """The mean update of a tick with its fixes, after :func:`propagate` (``s``), at the true
    ``pos``, ``vel`` with the gains K of :func:`covariance_step`. ``gps``, ``baro``: Python bools
    (static: an update that does not happen is not traced, and ``w_gps`` may be None without GPS)
    or traced flags (applied with ``jnp.where``); ``w_gps``: the tick's first N_GPS_NORMALS draws,
    ``w_tick`` the rest."""
    dtype = s.x.dtype
    rows = [s.x[a] for a in range(3)]
    if gps is not False:
        w_gps = jnp.asarray(w_gps, dtype)
        sig_p = jnp.stack([m.gps_h_noise_m, m.gps_h_noise_m, m.gps_v_noise_m])
        y_pos = pos + s.gps_bias + sig_p * w_gps[_SLICES["gps_pos"][0]:_SLICES["gps_pos"][1]]
        y_vel = vel + m.gps_vel_noise_m_s * w_gps[_SLICES["gps_vel"][0]:_SLICES["gps_vel"][1]]
        for a in range(3):
            rows[a] = _mean_update(rows[a], K[a, 0], 0, y_pos[a], gps)
            rows[a] = _mean_update(rows[a], K[a, 1], 1, y_vel[a], gps)
    if baro is not False:
        y_baro = pos[2] + s.baro_bias + m.baro_noise_m * _tick_draw(jnp.asarray(w_tick, dtype), "baro")[0]
        rows[2] = _mean_update(rows[2], K[2, 2], 0, y_baro, baro)
    return replace(s, x=jnp.stack(rows).astype(dtype))


def estimate(s: NavState):
    """(pos_est (3,), vel_est (3,), acc_est (3,)) of a state after its tick: acc_est is the
    bias-corrected IMU acceleration."""
    return s.x[:, 0], s.x[:, 1], s.imu - s.x[:, 2]


def step(m: NavigationModel, s: NavState, pos, vel, acc, normals):
    """One estimator tick at the true (pos, vel, acc) of this tick; ``normals`` (N_NORMALS,).

    Order: predict with the previous tick's IMU sample, then fuse this tick's GPS/baro if they
    arrive (GPS at ticks 0, gps_every, …; baro likewise), then sample the IMU for the next tick.
    Returns ((pos_est (3,), vel_est (3,), acc_est (3,)), new state); acc_est is the
    bias-corrected IMU acceleration. (:func:`covariance_step` + :func:`propagate` +
    :func:`fuse`; a batched simulation runs the covariance half once for the batch.)
    """
    assert s.P is not None, "step needs the covariance in the state (see covariance_step)"
    dtype = s.x.dtype
    w = jnp.asarray(normals, dtype)
    P, K = covariance_step(m, s.P, s.tick)
    gps_on, baro_on = fixes_at(m, s.tick)
    new = propagate(m, s, acc, w[N_GPS_NORMALS:])
    new = fuse(m, new, K, pos, vel, w[N_GPS_NORMALS:], w[:N_GPS_NORMALS], gps_on, baro_on)
    new = replace(new, P=P.astype(dtype))
    return estimate(new), new
