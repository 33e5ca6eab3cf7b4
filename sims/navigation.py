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
           (σ_vel²) and, on z, the baro (σ_baro²), each applied via ``jnp.where`` on its arrival
           flag. The GPS and baro biases are not states (as in ArduPilot's EKF3, which treats GPS
           error as white); they show up as slowly varying estimate errors.
Not modelled: GPS latency (ArduPilot fuses delayed GPS on a delayed time horizon), outliers,
magnetometer, attitude estimation (the attitude loop keeps its own sensor model).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import jax
import jax.numpy as jnp

from qftjax.errors import require

# normal draws per tick: GPS pos (3), GPS vel (3), GPS bias drive (3), baro (1), baro bias (1),
# accel white (3), accel bias drive (3)
_SLICES = dict(gps_pos=(0, 3), gps_vel=(3, 6), gps_bias=(6, 9), baro=(9, 10), baro_bias=(10, 11),
               acc=(11, 14), acc_bias=(14, 17))
N_NORMALS = 17
N_INIT_NORMALS = 7    # stationary initial biases: GPS (3), baro (1), accel (3)


@dataclass(frozen=True)
class NavigationConfig:
    """[navigation] section. SI units; noise values are 1σ per axis.

    enabled               false  fly both stacks' position loops on the estimate (code default
                                 off so configs without the section keep their numbers;
                                 sims/configs/paper.toml sets true)
    rate_hz               100    estimator rate = position-controller rate [PAPER rate]
    gps_rate_hz           5      GPS update rate (ArduPilot GPS_RATE_MS 200) [RECON]
    gps_h_noise_m         0.3    GPS horizontal white position noise [RECON]
    gps_v_noise_m         0.5    GPS vertical white position noise [RECON]
    gps_vel_noise_m_s     0.1    GPS (Doppler) velocity white noise [RECON]
    gps_bias_h_m          0.5    GPS horizontal bias, stationary σ [RECON]
    gps_bias_v_m          1.0    GPS vertical bias, stationary σ [RECON]
    gps_bias_tau_s        60     GPS bias correlation time [RECON]
    baro_rate_hz          20     barometer update rate [RECON]
    baro_noise_m          0.1    barometer white altitude noise [RECON]
    baro_bias_m           0.3    barometer bias (drift), stationary σ [RECON]
    baro_bias_tau_s       300    barometer bias correlation time [RECON]
    accel_noise_m_s2      0.05   accelerometer white noise per estimator sample [RECON]
    accel_bias_m_s2       0.05   accelerometer bias, stationary σ [RECON]
    accel_bias_tau_s      300    accelerometer bias correlation time [RECON]
    init_pos_sigma_m      1.0    initial filter position σ [RECON]
    init_vel_sigma_m_s    0.5    initial filter velocity σ [RECON]

    The filter's noise model uses the same σ (a matched filter), except that it treats GPS
    position error as white with variance σ_white² + σ_bias² (the bias is not a state).
    """

    enabled: bool = False
    rate_hz: float = 100.0
    gps_rate_hz: float = 5.0
    gps_h_noise_m: float = 0.3
    gps_v_noise_m: float = 0.5
    gps_vel_noise_m_s: float = 0.1
    gps_bias_h_m: float = 0.5
    gps_bias_v_m: float = 1.0
    gps_bias_tau_s: float = 60.0
    baro_rate_hz: float = 20.0
    baro_noise_m: float = 0.1
    baro_bias_m: float = 0.3
    baro_bias_tau_s: float = 300.0
    accel_noise_m_s2: float = 0.05
    accel_bias_m_s2: float = 0.05
    accel_bias_tau_s: float = 300.0
    init_pos_sigma_m: float = 1.0
    init_vel_sigma_m_s: float = 0.5

    @classmethod
    def from_dict(cls, d: dict | None) -> "NavigationConfig":
        d = dict(d or {})
        names = {f.name for f in fields(cls)}
        for k, v in d.items():
            require(k in names, f"navigation.{k}", v, f"one of {sorted(names)}")
        return cls(**d).validate()

    def validate(self) -> "NavigationConfig":
        positive = {"rate_hz", "gps_rate_hz", "baro_rate_hz", "gps_bias_tau_s", "baro_bias_tau_s",
                    "accel_bias_tau_s", "init_pos_sigma_m", "init_vel_sigma_m_s"}
        require(isinstance(self.enabled, bool), "navigation.enabled", self.enabled, "true or false")
        for f in fields(self):
            if f.name == "enabled":
                continue
            v = getattr(self, f.name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            strict = f.name in positive
            require(ok and (v > 0 if strict else v >= 0), f"navigation.{f.name}", v,
                    f"a finite number {'> 0' if strict else '>= 0'}")
        for k in ("gps_rate_hz", "baro_rate_hz"):
            r = self.rate_hz / getattr(self, k)
            require(abs(r - round(r)) < 1e-9 and round(r) >= 1, f"navigation.{k}",
                    getattr(self, k), f"a divisor of navigation.rate_hz = {self.rate_hz}")
        require(self.gps_h_noise_m ** 2 + self.gps_bias_h_m ** 2 > 0, "navigation.gps_h_noise_m",
                self.gps_h_noise_m, "> 0 (or gps_bias_h_m > 0): the filter needs R > 0")
        require(self.gps_v_noise_m ** 2 + self.gps_bias_v_m ** 2 > 0, "navigation.gps_v_noise_m",
                self.gps_v_noise_m, "> 0 (or gps_bias_v_m > 0): the filter needs R > 0")
        require(self.gps_vel_noise_m_s > 0, "navigation.gps_vel_noise_m_s", self.gps_vel_noise_m_s,
                "> 0 (the filter needs R > 0)")
        require(self.baro_noise_m ** 2 + self.baro_bias_m ** 2 > 0, "navigation.baro_noise_m",
                self.baro_noise_m, "> 0 (or baro_bias_m > 0): the filter needs R > 0")
        return self

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def build(self, dtype=jnp.float64) -> "NavigationModel":
        """The numeric model (pytree of scalars, differentiable) with static update periods."""
        f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        names = [fl.name for fl in fields(self) if fl.name not in ("enabled", "rate_hz",
                                                                   "gps_rate_hz", "baro_rate_hz")]
        return NavigationModel(**{k: f(getattr(self, k)) for k in names}, dt=self.dt,
                               gps_every=int(round(self.rate_hz / self.gps_rate_hz)),
                               baro_every=int(round(self.rate_hz / self.baro_rate_hz)))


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
    P: jax.Array            # (3, 3, 3) per-axis covariance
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


def init(m: NavigationModel, pos0, vel0, normals=None) -> NavState:
    """Filter started at (pos0, vel0) with P0 = diag(σ_p0², σ_v0², σ_ba²); sensor biases drawn
    from their stationary laws with ``normals`` (N_INIT_NORMALS,) (None: zero biases)."""
    pos0 = jnp.asarray(pos0)
    dtype = jnp.result_type(pos0, m.gps_h_noise_m)
    n = jnp.zeros(N_INIT_NORMALS, dtype) if normals is None else jnp.asarray(normals, dtype)
    gb = jnp.stack([m.gps_bias_h_m, m.gps_bias_h_m, m.gps_bias_v_m]) * n[0:3]
    x = jnp.stack([pos0, jnp.asarray(vel0, dtype), jnp.zeros(3, dtype)], axis=1).astype(dtype)
    P0 = jnp.diag(jnp.stack([m.init_pos_sigma_m ** 2, m.init_vel_sigma_m_s ** 2,
                             m.accel_bias_m_s2 ** 2])).astype(dtype)
    return NavState(gps_bias=gb, baro_bias=m.baro_bias_m * n[3], acc_bias=m.accel_bias_m_s2 * n[4:7],
                    imu=jnp.zeros(3, dtype), x=x, P=jnp.broadcast_to(P0, (3, 3, 3)),
                    tick=jnp.zeros((), jnp.int32))


def _scalar_update(x, P, i, y, r, on):
    """Kalman update of one axis' (x (3,), P (3,3)) with a measurement of state ``i``."""
    s = P[i, i] + r
    k = P[:, i] / s
    xn = x + k * (y - x[i])
    Pn = P - jnp.outer(k, P[i, :])
    Pn = 0.5 * (Pn + Pn.T)
    return jnp.where(on, xn, x), jnp.where(on, Pn, P)


def step(m: NavigationModel, s: NavState, pos, vel, acc, normals):
    """One estimator tick at the true (pos, vel, acc) of this tick; ``normals`` (N_NORMALS,).

    Order: predict with the previous tick's IMU sample, then fuse this tick's GPS/baro if they
    arrive (GPS at ticks 0, gps_every, …; baro likewise), then sample the IMU for the next tick.
    Returns ((pos_est (3,), vel_est (3,), acc_est (3,)), new state); acc_est is the
    bias-corrected IMU acceleration.
    """
    dtype = s.x.dtype
    w = jnp.asarray(normals, dtype)
    g = lambda k: w[_SLICES[k][0]:_SLICES[k][1]]  # noqa: E731
    F, Q = axis_model(m)
    # sensor error processes (advance every tick)
    gb_sig = jnp.stack([m.gps_bias_h_m, m.gps_bias_h_m, m.gps_bias_v_m])
    gps_bias = _gm(s.gps_bias, _phi(m, m.gps_bias_tau_s), gb_sig, g("gps_bias"))
    baro_bias = _gm(s.baro_bias, _phi(m, m.baro_bias_tau_s), m.baro_bias_m, g("baro_bias")[0])
    # predict (skipped on the very first tick: no IMU sample yet)
    first = s.tick == 0
    u = s.imu
    x_pred = jax.vmap(lambda xa, ua: F @ xa + jnp.stack([0.5 * m.dt ** 2, m.dt, 0.0]).astype(dtype) * ua
                      )(s.x, u)
    P_pred = jnp.einsum("ij,ajk,lk->ail", F, s.P, F) + Q
    x = jnp.where(first, s.x, x_pred)
    P = jnp.where(first, s.P, P_pred)
    # measurements
    gps_on = (s.tick % m.gps_every) == 0
    baro_on = (s.tick % m.baro_every) == 0
    sig_p = jnp.stack([m.gps_h_noise_m, m.gps_h_noise_m, m.gps_v_noise_m])
    y_pos = pos + gps_bias + sig_p * g("gps_pos")
    y_vel = vel + m.gps_vel_noise_m_s * g("gps_vel")
    y_baro = pos[2] + baro_bias + m.baro_noise_m * g("baro")[0]
    r_pos, r_vel, r_baro = measurement_variances(m)
    xs, Ps = [], []
    for a in range(3):
        xa, Pa = _scalar_update(x[a], P[a], 0, y_pos[a], r_pos[a], gps_on)
        xa, Pa = _scalar_update(xa, Pa, 1, y_vel[a], r_vel, gps_on)
        if a == 2:
            xa, Pa = _scalar_update(xa, Pa, 0, y_baro, r_baro, baro_on)
        xs.append(xa)
        Ps.append(Pa)
    x, P = jnp.stack(xs), jnp.stack(Ps)
    # IMU sample of this tick (input of the next prediction)
    acc_bias = _gm(s.acc_bias, _phi(m, m.accel_bias_tau_s), m.accel_bias_m_s2, g("acc_bias"))
    imu = acc + s.acc_bias + m.accel_noise_m_s2 * g("acc")
    new = NavState(gps_bias=gps_bias.astype(dtype), baro_bias=baro_bias.astype(dtype),
                   acc_bias=acc_bias.astype(dtype), imu=imu.astype(dtype), x=x.astype(dtype),
                   P=P.astype(dtype), tick=s.tick + 1)
    return (x[:, 0], x[:, 1], imu - x[:, 2]), new
