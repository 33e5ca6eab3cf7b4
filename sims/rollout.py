"""Multi-rate closed-loop quadrotor simulation in ``lax.scan``, vectorised over plants x wind cases.

How to plug controllers in
--------------------------
Controllers follow :mod:`sims.controllers.base`: a *position* controller
``step(state, obs, ref, dt) -> (AttitudeSetpoint, state)`` at ``SimConfig.pos_rate_hz`` (100 Hz)
and an *attitude* controller ``step(state, obs, setpoint, dt) -> (torques (3,) N m, state)`` at
``SimConfig.att_rate_hz`` (400 Hz); yaw is handled inside the attitude controller (from
``setpoint.yaw_rate``). Both must be pytrees (``jax.tree_util.register_dataclass``) with their
tunable numbers as leaves, so ``jax.grad`` reaches them. They see one plant (unbatched
``Observation``); the simulator vmaps. Pass them as ``ControllerStack(position, attitude)``.
A position controller whose class sets ``runs_every_attitude_tick = True`` (ArduCopter's
AC_PosControl: ``update_flight_mode`` is a 400 Hz fast task) is stepped at every attitude tick
with ``dt`` = 1/att_rate_hz; between estimator updates it reads the navigation estimate
propagated by the bias-corrected IMU acceleration (the EKF's output predictor), or the last
measured position and velocity without a navigation model. One that also sets
``advances_path_clock = True`` (ArduCopter: AC_WPNav's ``track_dt_scalar``) owns the reference's
clock: each tick its ``path_clock_rate(state, obs, dt)`` (0-1) advances the clock, and the tick
reads the reference table there (:func:`reference_at`), for the controller, the metrics and the
recorded ``ref_pos``; other stacks read the table at the tick's time.
Per tick: sensors -> (every pos tick) position controller -> setpoint; if
``Reference.use_attitude_ref`` the setpoint is (ref.euler roll, pitch, yaw_rate 0, thrust = m g of
the true plant) instead -> attitude controller -> torques -> mixer (+ clipping) -> rotor commands,
held for ``substeps`` RK4 steps. Conventions: world z up, x forward, y left; positive pitch
accelerates +x, positive roll accelerates -y (see quadrotor/dynamics.py).

Example::

    res = simulate(params, wind, ControllerStack(PIDPosition(), PIDAttitude()), traj.at,
                   Disturbance(), SimConfig(duration_s=10.0), key=jax.random.key(0))
    res.status, res.metrics["pos_mae_m"]

``params`` (VehicleParams) and ``wind`` (WindCases) carry the same leading batch size B (use
:func:`cross` for every plant x every wind case); the controller stack, reference and disturbance
are shared by the batch. ``rollout`` is the pure differentiable core (``jax.grad`` through it;
``SimConfig.remat_tick`` checkpoints every position tick, so a gradient stores one carry per tick;
``SimConfig.remat_segment_s`` adds an outer segment level for very long horizons); ``simulate_chunked``
runs any number of samples in bounded memory. Samples never raise: each carries a status code
(STATUS_*), its state is frozen at the first failure so no NaN leaks into the metrics.

Per tick only what changes per tick and per sample: the navigation filter's covariance and gains
(the same for every sample) are run once for the batch before the scan (:func:`_nav_schedule`)
and the GPS/baro updates are traced per kind of tick (a ``lax.switch`` on the tick, not a
per-sample select), a ``series`` row is built only on the ticks kept (``record_every``), and
wind terms the batch does not have (shear, gust, a series: ``WindFeatures``) are not traced.
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any, TypeVar, dataclass_transform

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import require
from sims import navigation as navm
from sims.controllers.base import AttitudeSetpoint, Observation, Reference
from sims.environment.disturbances import Disturbance
from sims.environment.wind import N_DRYDEN, WindCases, WindFeatures, dryden_step, wind_at
from sims.navigation import NavigationConfig, NavState
from sims.rng import key_words, normals
from sims.sensors import SensorConfig, lowpass2p_coeffs, lowpass2p_reset, lowpass2p_step, sense
from sims.sim_config import SimConfig  # the [sim] section (no JAX)
from sims.vehicle.dynamics import Env, PlantState, euler_from_quat, hover_state, integrate_tick
from sims.vehicle.mixer import mix
from sims.vehicle.params import GRAVITY, VehicleParams, validate_params

STATUS_OK, STATUS_ATTITUDE, STATUS_POSITION, STATUS_NONFINITE, STATUS_SATURATED = 0, 1, 2, 3, 4
STATUS_NAMES = {0: "ok", 1: "diverged_attitude", 2: "diverged_position", 3: "non_finite",
                4: "saturated"}


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ControllerStack:
    position: Any
    attitude: Any


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class RolloutResult:
    """Per-sample outputs (leading axis B). ``metrics`` holds means over the ticks before failure:
    att_mae_rad (B, 2) |roll, pitch - setpoint|, att_mse_rad2 (B, 2), pos_mae_m (B, 3) |pos - ref|,
    pos_mse_m2 (B, 3), sat_fraction (B,), ticks (B,) ticks counted. ``series`` (dict or None):
    arrays (B, T, ...) recorded every ``record_every`` position ticks (t, pos, vel, euler, rates,
    rotor, sp = (roll, pitch, yaw_rate, thrust), ref_pos; est_pos with navigation)."""

    status: jax.Array
    fail_time_s: jax.Array
    metrics: dict
    final_state: PlantState
    series: dict | None


def cross(params: VehicleParams, wind: WindCases):
    """Every plant with every wind case: batches of size P*W (plant-major)."""
    P = params.batch_size or 1
    W = wind.size
    p = jax.tree_util.tree_map(lambda a: jnp.repeat(jnp.broadcast_to(a, (P,)), W), params)
    w = jax.tree_util.tree_map(lambda a: jnp.tile(a, (P,) + (1,) * (a.ndim - 1)), wind)
    return p, w


def reference_table(reference, cfg: SimConfig) -> Reference:
    """Evaluate a reference function of t (or an object with ``.at``) on the attitude-tick grid."""
    fn = reference.at if hasattr(reference, "at") else reference
    n = cfg.n_pos * cfg.ratio
    t = jnp.arange(n, dtype=cfg.jdtype) * jnp.asarray(cfg.dt_att, cfg.jdtype)
    tab = jax.vmap(fn)(t)
    return jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, cfg.jdtype if jnp.issubdtype(a.dtype, jnp.floating) else a.dtype),
        tab)


def reference_at(tab: Reference, tau) -> Reference:
    """The reference table read at a fractional row ``tau`` (attitude ticks; clipped to the
    table): linear between rows for floats, the lower row for flags. Exact at integer ``tau``."""
    n = tab.pos.shape[0]
    tau = jnp.clip(tau, 0, n - 1)
    i0 = jnp.floor(tau).astype(jnp.int32)
    i1 = jnp.minimum(i0 + 1, n - 1)
    w = tau - i0.astype(tau.dtype)

    def row(a):
        if jnp.issubdtype(a.dtype, jnp.floating):
            return a[i0] + w.astype(a.dtype) * (a[i1] - a[i0])
        return a[i0]
    return jax.tree_util.tree_map(row, tab)


def _select(ok, new, old):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)


_T = TypeVar("_T")


@dataclass_transform(frozen_default=True)     # lets type checkers see the frozen dataclass
def _pytree(cls: type[_T]) -> type[_T]:
    return jax.tree_util.register_dataclass(dataclass(frozen=True)(cls))


@_pytree
class MetricSums:
    """Running sums over the live attitude ticks of one sample (tuples of scalars per axis)."""

    att_abs: tuple          # (2,) sum |roll, pitch - setpoint|, rad
    att_sq: tuple           # (2,) sum of squares, rad²
    pos_abs: tuple          # (3,) sum |pos - ref|, m
    pos_sq: tuple           # (3,) sum of squares, m²
    sat: jax.Array          # () ticks with a saturated rotor command
    ticks: jax.Array        # () ticks counted

    @staticmethod
    def zeros(zero) -> "MetricSums":
        return MetricSums((zero,) * 2, (zero,) * 2, (zero,) * 3, (zero,) * 3, zero, zero)

    def add(self, w, att_err, pos_err, sat) -> "MetricSums":
        """Add one tick with weight ``w`` (1 live, 0 failed); errors as tuples of scalars."""
        acc = lambda a, new: tuple(ai + w * ni for ai, ni in zip(a, new))  # noqa: E731
        return MetricSums(acc(self.att_abs, [jnp.abs(e) for e in att_err]),
                          acc(self.att_sq, [e * e for e in att_err]),
                          acc(self.pos_abs, [jnp.abs(e) for e in pos_err]),
                          acc(self.pos_sq, [e * e for e in pos_err]),
                          self.sat + w * sat, self.ticks + w)

    def means(self) -> dict:
        """The ``RolloutResult.metrics`` dict: means over the ticks counted."""
        nt = jnp.maximum(self.ticks, 1.0)
        return dict(att_mae_rad=jnp.stack(self.att_abs) / nt, att_mse_rad2=jnp.stack(self.att_sq) / nt,
                    pos_mae_m=jnp.stack(self.pos_abs) / nt, pos_mse_m2=jnp.stack(self.pos_sq) / nt,
                    sat_fraction=self.sat / nt, ticks=self.ticks)


@_pytree
class RolloutCarry:
    """The scan carry of one sample: plant, sensor and controller states, status, metric sums."""

    x: PlantState           # true plant state
    eu: tuple               # (3,) true Euler angles of x, rad
    dry: tuple              # Dryden filter states (N_DRYDEN,)
    filt: tuple             # (3,) sensor's filtered Euler angles, rad
    att_s: Any           # attitude controller state
    pos_s: Any           # position controller state
    sp: AttitudeSetpoint    # held position-loop setpoint
    status: jax.Array       # () int32 STATUS_* (0 while alive)
    fail_t: jax.Array       # () time of the first failure, s (inf while alive)
    m: MetricSums
    imu: Any = None      # ImuCarry: the IMU's two-pole filter states
    nav: Any = None      # NavCarry with a navigation model, else None (empty pytree)
    held_pv: tuple = ()     # (pos (3,), vel (3,)) the position loop read on the last position tick
    path_t: Any = ()     # () the reference's clock in attitude ticks (a position controller
                            # that ``advances_path_clock``), else ()


@_pytree
class ImuCarry:
    """IMU filter states (ArduPilot LowPassFilter2p delay elements) and the true velocity of the
    previous attitude tick (the accelerometer senses its backward difference)."""

    gyro: tuple             # (d1, d2), each (3,) rad/s
    acc: tuple              # (d1, d2), each (3,) m/s²
    vel_prev: tuple         # (3,) m/s


@_pytree
class NavCarry:
    """Navigation model state and the true velocity of the previous position tick (the true
    acceleration fed to the IMU model is its backward difference over one position period)."""

    s: NavState
    vel_prev: tuple         # (3,) m/s


@_pytree
class Health:
    """Status of a new plant state: failure code and the tracking errors the metrics use."""

    code: jax.Array         # () STATUS_* of this state (0 = fine)
    eu: tuple               # (3,) Euler angles, rad
    pos_err: tuple          # (3,) pos - ref, m


@dataclass(frozen=True)
class _SampleRun:
    """One plant/wind sample's closed loop: the pieces ``_single`` scans (plain Python object
    built inside the trace; its array fields are tracers)."""

    cfg: SimConfig
    scfg: SensorConfig
    p: VehicleParams
    wc: WindCases
    ctrl: ControllerStack
    dist: Disturbance
    kw: tuple               # key words of this sample's counter-based noise
    dir_cs: tuple           # (cos, sin) of the mean wind direction
    nav: Any = None      # sims.navigation.NavigationModel or None (white-noise pos/vel)
    ref_tab: Any = None  # the whole Reference table, when the path clock runs (path_clock)
    nav_fixes: tuple = ()   # the (GPS, baro) arrivals of the flight's estimator ticks, one traced
                            # branch each (navigation.fix_schedule)
    wind_features: WindFeatures | None = None  # the wind terms the batch has (None: all)

    @property
    def dtype(self):
        return self.cfg.jdtype

    @property
    def gimbal(self) -> bool:
        return self.cfg.mode == "gimbal"

    @property
    def gyro_coeffs(self):
        return lowpass2p_coeffs(self.cfg.att_rate_hz, self.scfg.gyro_filter_hz)

    @property
    def acc_coeffs(self):
        return lowpass2p_coeffs(self.cfg.att_rate_hz, self.scfg.accel_filter_hz)

    @property
    def position_every_tick(self) -> bool:
        return bool(getattr(type(self.ctrl.position), "runs_every_attitude_tick", False))

    @property
    def path_clock(self) -> bool:
        """The position controller sets the reference's clock (``advances_path_clock``:
        ArduCopter's track_dt_scalar); it must run every attitude tick."""
        on = bool(getattr(type(self.ctrl.position), "advances_path_clock", False))
        if on and not self.position_every_tick:
            raise ValueError(f"{type(self.ctrl.position).__name__}: advances_path_clock needs "
                             "runs_every_attitude_tick")
        return on

    def advance_path(self, c: RolloutCarry, obs: Observation):
        """Advance the reference's clock by the position controller's rate (ticks of dt_att)
        and read the reference there (linear between table rows). Frozen after a failure."""
        rate, pos_s = self.ctrl.position.path_clock_rate(c.pos_s, obs, self.cfg.dt_att)
        live = c.status == 0
        tau = jnp.where(live, c.path_t + rate, c.path_t)
        return replace(c, path_t=tau, pos_s=_select(live, pos_s, c.pos_s)), \
            reference_at(self.ref_tab, tau)

    @property
    def senses_acc(self) -> bool:
        """The position controller reads an accelerometer (``reads_acceleration``) and a
        navigation model supplies it; otherwise the 400 Hz accelerometer path is not traced."""
        return self.nav is not None and bool(getattr(type(self.ctrl.position), "reads_acceleration", False))

    def init_carry(self, x0: PlantState) -> RolloutCarry:
        dtype = self.dtype
        zero = jnp.zeros((), dtype)
        eu0 = euler_from_quat(x0.quat)
        sp0 = AttitudeSetpoint(roll=zero, pitch=zero, yaw_rate=zero, thrust=self.p.mass * GRAVITY)
        z3 = jnp.zeros(3, dtype)
        imu = ImuCarry(gyro=lowpass2p_reset(jnp.stack(x0.omega), self.gyro_coeffs),
                       acc=lowpass2p_reset(z3, self.acc_coeffs), vel_prev=tuple(x0.vel))
        carry = RolloutCarry(x=x0, eu=tuple(eu0), dry=tuple(self.wc.x0[i] for i in range(N_DRYDEN)),
                             filt=tuple(eu0), att_s=self.ctrl.attitude.init(),
                             pos_s=self.ctrl.position.init(), sp=sp0,
                             status=jnp.zeros((), jnp.int32), fail_t=jnp.asarray(jnp.inf, dtype),
                             m=MetricSums.zeros(zero), imu=imu, nav=self.init_nav(x0),
                             held_pv=(jnp.stack(x0.pos), jnp.stack(x0.vel)) if self.position_every_tick else (),
                             # one tick before the first: the first tick reads row 0 at rate 1
                             path_t=-jnp.ones((), dtype) if self.path_clock else ())
        return jax.tree_util.tree_map(
            lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a,
            carry)

    def init_nav(self, x0: PlantState):
        """Navigation state at the true initial state (stream 4: stationary sensor biases)."""
        if self.nav is None:
            return None
        n0 = jnp.stack(normals(self.kw, 0, 4, navm.N_INIT_NORMALS, self.dtype))
        s = navm.init(self.nav, jnp.stack(x0.pos), jnp.stack(x0.vel), n0)
        # the covariance is the batch's, in the schedule the scan reads (navigation.gain_schedule)
        return NavCarry(replace(s, P=None), tuple(x0.vel))

    def navigate(self, c: RolloutCarry, kp, obs: Observation, navx):
        """One estimator tick (stream 3) at the true state; the estimate replaces the observed
        position and velocity. ``navx``: this tick's (gains K (3, 3, 3), index into
        ``nav_fixes``) of the batch's shared schedule: the mean update of this tick's kind of
        fixes only (one traced branch per kind, chosen by the tick, not by the sample), and the
        GPS draws only on a GPS tick (the same numbers as drawing all N_NORMALS every tick)."""
        x, dtype, m = c.x, self.dtype, self.nav
        dtp = self.cfg.dt_att * self.cfg.ratio
        pos, vel = jnp.stack(x.pos), jnp.stack(x.vel)
        acc = (vel - jnp.stack(c.nav.vel_prev)) / dtp
        gains, fix = navx
        n_gps = navm.N_GPS_NORMALS
        w = jnp.stack(normals(self.kw, kp, 3, navm.N_NORMALS - n_gps, dtype, start=n_gps))
        s = navm.propagate(m, c.nav.s, acc, w)

        def fuse(gps: bool, baro: bool):
            def branch(s):
                w_gps = jnp.stack(normals(self.kw, kp, 3, n_gps, dtype)) if gps else None
                return navm.fuse(m, s, gains, pos, vel, w, w_gps, gps, baro)
            return branch
        branches = [fuse(gps, baro) for gps, baro in self.nav_fixes]
        s = branches[0](s) if len(branches) == 1 else jax.lax.switch(fix, branches, s)
        pe, ve, _ = navm.estimate(s)
        obs = replace(obs, pos=pe.astype(dtype), vel=ve.astype(dtype))
        return replace(c, nav=NavCarry(s, tuple(x.vel))), obs

    def predicted_estimate(self, c: RolloutCarry, j):
        """Position and velocity estimate ``j`` attitude ticks after the last estimator update,
        propagated by its bias-corrected IMU acceleration (the EKF output predictor)."""
        x = c.nav.s.x
        a = c.nav.s.imu - x[:, 2]
        tau = jnp.asarray(j, self.dtype) * self.cfg.dt_att
        return x[:, 0] + x[:, 1] * tau + 0.5 * a * tau * tau, x[:, 1] + a * tau

    def setpoint(self, ref: Reference, sp_pos: AttitudeSetpoint) -> AttitudeSetpoint:
        """The position loop's setpoint, or the attitude reference when the loop is bypassed."""
        zero = jnp.zeros((), self.dtype)
        sp_att = AttitudeSetpoint(roll=ref.euler[0], pitch=ref.euler[1], yaw_rate=zero,
                                  thrust=self.p.mass * GRAVITY)
        return _select(ref.use_attitude_ref, sp_att, sp_pos)

    def plant_step(self, c: RolloutCarry, cmd, t) -> PlantState:
        """Integrate the plant over one attitude tick with the rotor commands held."""
        cfg = self.cfg
        wind = wind_at(self.wc, c.dry, t, c.x.pos[2], turbulence=cfg.turbulence, dir_cs=self.dir_cs,
                       features=self.wind_features)
        fw, tb, pfw, pb = self.dist.terms(t)
        return integrate_tick(self.p, c.x, cmd, Env(wind, fw, tb, pfw, pb), cfg.dt_att, cfg.substeps,
                              self.gimbal, cfg.gimbal_friction, unroll=cfg.unroll)

    def health(self, xn: PlantState, ref: Reference) -> Health:
        """Failure code of the new state: non-finite, tilt or (free mode) position divergence."""
        cfg = self.cfg
        eu = euler_from_quat(xn.quat)
        leaves = (*xn.pos, *xn.vel, *xn.quat, *xn.omega, *xn.rotor)
        finite = jnp.isfinite(sum(v * 0.0 for v in leaves))     # NaN iff any leaf is inf/NaN
        max_tilt = math.radians(cfg.max_tilt_deg)
        tilt_bad = (jnp.abs(eu[0]) > max_tilt) | (jnp.abs(eu[1]) > max_tilt)
        pe = tuple(xn.pos[i] - ref.pos[i] for i in range(3))
        pos_bad = (pe[0] ** 2 + pe[1] ** 2 + pe[2] ** 2 > cfg.max_pos_err_m ** 2) & (not self.gimbal) \
            & ~ref.use_attitude_ref
        code = jnp.where(~finite, STATUS_NONFINITE, jnp.where(tilt_bad, STATUS_ATTITUDE,
                                                              jnp.where(pos_bad, STATUS_POSITION, 0)))
        return Health(code, eu, pe)

    def att_tick(self, c: RolloutCarry, k, ref: Reference, obs: Observation, filt):
        """Attitude controller, mixer and plant over tick k; the state freezes at a failure."""
        dt, dtype = self.cfg.dt_att, self.dtype
        t = k.astype(dtype) * dt
        sp = self.setpoint(ref, c.sp)
        tau, att_s = self.ctrl.attitude.step(c.att_s, obs, sp, dt)
        cmd, sat = mix(self.p, sp.thrust, (tau[0], tau[1], tau[2]))
        xn = self.plant_step(c, cmd, t)
        h = self.health(xn, ref)
        alive = c.status == 0
        fails = alive & (h.code != 0)
        live = alive & ~fails
        ea = (h.eu[0] - sp.roll, h.eu[1] - sp.pitch)
        m = c.m.add(live.astype(dtype), ea, h.pos_err, sat.astype(dtype))
        out = replace(c, x=_select(live, xn, c.x), eu=_select(live, h.eu, c.eu),
                      filt=_select(live, filt, c.filt), att_s=_select(live, att_s, c.att_s),
                      status=jnp.where(fails, h.code, c.status),
                      fail_t=jnp.where(fails, t + dt, c.fail_t), m=m)
        return out, sp

    def observe(self, c: RolloutCarry, k, kp=None):
        """Sensors at attitude tick k (kp: the position-tick index when this is one); advances the
        Dryden filters. Returns (carry, Observation, new sensor filter state)."""
        dtype, x = self.dtype, c.x
        noise = None
        if self.cfg.sensor_noise and self.scfg.noisy:
            noise = normals(self.kw, k, 0, 6, dtype)
            if kp is not None and self.nav is None:
                noise = noise + normals(self.kw, kp, 2, 6, dtype)
        if self.cfg.turbulence:
            c = replace(c, dry=dryden_step(self.wc, c.dry, normals(self.kw, k, 1, N_DRYDEN, dtype)))
        obs, filt = sense(self.scfg, self.cfg.dt_att, x.pos, x.vel, c.eu, x.omega, c.filt, noise)
        rates, gyro = lowpass2p_step(obs.rates, c.imu.gyro, self.gyro_coeffs)
        acc_d = c.imu.acc
        if self.senses_acc:
            # accelerometer: this tick's velocity change + the navigation model's true bias and
            # white noise (its per-estimator-sample sigma scaled to the attitude rate), filtered at
            # INS_ACCEL_FILTER, corrected by the estimator's bias estimate
            a = (jnp.stack(x.vel) - jnp.stack(c.imu.vel_prev)) / self.cfg.dt_att + c.nav.s.acc_bias
            if self.cfg.sensor_noise:
                a = a + self.nav.accel_noise_m_s2 * math.sqrt(self.cfg.ratio) * jnp.stack(
                    normals(self.kw, k, 5, 3, dtype))
            a_f, acc_d = lowpass2p_step(a, acc_d, self.acc_coeffs)
            obs = replace(obs, acc=(a_f - c.nav.s.x[:, 2]).astype(dtype))
        c = replace(c, imu=ImuCarry(gyro=gyro, acc=acc_d, vel_prev=tuple(x.vel)))
        return c, replace(obs, rates=rates.astype(dtype)), filt

    def inner_tick(self, c: RolloutCarry, k, ref: Reference, j=None):
        """An attitude tick without an estimator update (``j``: ticks since the last one); a
        position controller that runs every attitude tick steps here too."""
        c, obs, filt = self.observe(c, k)
        if self.position_every_tick:
            if self.nav is not None:
                pe, ve = self.predicted_estimate(c, j)
            else:
                pe, ve = c.held_pv
            obs_p = replace(obs, pos=pe.astype(self.dtype), vel=ve.astype(self.dtype))
            if self.path_clock:
                c, ref = self.advance_path(c, obs_p)
            c = self.position_step(c, obs_p, ref, self.cfg.dt_att)
        return self.att_tick(c, k, ref, obs, filt)

    def position_step(self, c: RolloutCarry, obs: Observation, ref: Reference, dt) -> RolloutCarry:
        """The position controller on ``obs``; its setpoint is held until its next step."""
        sp_new, pos_s = self.ctrl.position.step(c.pos_s, obs, ref, dt)
        live = c.status == 0
        return replace(c, sp=_select(live, sp_new, c.sp), pos_s=_select(live, pos_s, c.pos_s))

    def pos_tick(self, c: RolloutCarry, xs):
        """One position tick: position controller, then ``ratio`` attitude ticks. Returns the
        carry and the setpoint of the last attitude tick."""
        cfg = self.cfg
        # kp: position-tick index, refs: (ratio,) references, navx: the navigation schedule's
        # (gains, fix index) of this tick (None without a navigation model)
        kp, refs, navx = xs
        k0 = kp * cfg.ratio
        ref = jax.tree_util.tree_map(lambda a: a[0], refs)
        c, obs, filt = self.observe(c, k0, kp)
        if self.nav is not None:
            c, obs = self.navigate(c, kp, obs, navx)
        every = self.position_every_tick
        if every:
            c = replace(c, held_pv=(obs.pos, obs.vel))
        if self.path_clock:
            c, ref = self.advance_path(c, obs)
        c = self.position_step(c, obs, ref, cfg.dt_att if every else cfg.dt_att * cfg.ratio)
        c, sp_out = self.att_tick(c, k0, ref, obs, filt)

        def inner(c, j):
            return self.inner_tick(c, k0 + j, jax.tree_util.tree_map(lambda a: a[j], refs), j)
        if cfg.ratio > 1:
            if cfg.unroll:
                for j in range(1, cfg.ratio):
                    c, sp_out = inner(c, j)
            else:
                c, sps = jax.lax.scan(inner, c, jnp.arange(1, cfg.ratio))
                sp_out = jax.tree_util.tree_map(lambda a: a[-1], sps)
        return c, sp_out

    def recorded(self, c: RolloutCarry, sp: AttitudeSetpoint, refs: Reference) -> dict:
        """The ``series`` row of the state after a position tick (``sp``: its last setpoint,
        ``refs``: its (ratio,) references)."""
        ref_pos = reference_at(self.ref_tab, c.path_t).pos if self.path_clock else refs.pos[-1]
        return self.record(c, sp, ref_pos)

    @staticmethod
    def record(c: RolloutCarry, sp: AttitudeSetpoint, ref_pos) -> dict:
        """One row of ``RolloutResult.series``; with a navigation model also ``est_pos`` (the
        position estimate after this tick's update)."""
        x = c.x
        out = dict(pos=jnp.stack(x.pos), vel=jnp.stack(x.vel), euler=jnp.stack(c.eu),
                   rates=jnp.stack(x.omega), rotor=jnp.stack(x.rotor),
                   sp=jnp.stack([sp.roll, sp.pitch, sp.yaw_rate, sp.thrust]), ref_pos=ref_pos)
        if c.nav is not None:
            out["est_pos"] = c.nav.s.x[:, 0]
        return out

    @property
    def record_block(self) -> int:
        """Position ticks per step of the segment's scan: ``record_every`` when it divides the
        segment (a row is recorded at the end of each block, so only the rows kept are built),
        else 1 (a row every tick, thinned after the scan; also without recording)."""
        k, seg = self.cfg.record_every, self.cfg.seg_len
        return k if k > 1 and seg % k == 0 else 1

    def scan(self, carry: RolloutCarry, ref_tab: Reference, nav_sched=None):
        """Every position tick, in segments (``remat_segment_s``) of checkpointed ticks, with a
        ``series`` row per recorded tick (see :attr:`record_block`). ``nav_sched``: None or the
        navigation schedule (gains (n_pos, 3, 3, 3), fix index (n_pos,)), read tick by tick."""
        cfg = self.cfg
        n_pos, seg, blk = cfg.n_pos, cfg.seg_len, self.record_block
        refs = jax.tree_util.tree_map(lambda a: a.reshape((n_pos, cfg.ratio) + a.shape[1:]), ref_tab)
        lead = (n_pos // seg, seg) if blk == 1 else (n_pos // seg, seg // blk, blk)
        xs = jax.tree_util.tree_map(lambda a: a.reshape(lead + a.shape[1:]),
                                    (jnp.arange(n_pos, dtype=jnp.int32), refs, nav_sched))
        # remat per position tick: the backward pass recomputes each tick from its carry, so the
        # saved residuals are one carry per tick instead of every RK4 intermediate (no effect
        # without grad)
        tick = jax.checkpoint(self.pos_tick) if cfg.remat_tick else self.pos_tick

        if not cfg.record_every:
            def step(c, x):
                return tick(c, x)[0], None
        elif blk == 1:
            def step(c, x):
                c, sp = tick(c, x)
                return c, self.recorded(c, sp, x[1])
        else:
            def step(c, x):
                # blk ticks, then the row of the last one (its setpoint rides in the carry)
                (c, sp), _ = jax.lax.scan(lambda cs, xi: (tick(cs[0], xi), None), (c, c.sp), x)
                return c, self.recorded(c, sp, jax.tree_util.tree_map(lambda a: a[-1], x[1]))

        def segment(c, x):
            return jax.lax.scan(step, c, x)
        if cfg.remat_segment_s > 0:
            segment = jax.checkpoint(segment)
        return jax.lax.scan(segment, carry, xs)

    def series(self, rec):
        """The recorded rows, every ``record_every`` position ticks (thinned here when the scan
        recorded every tick), with their times."""
        cfg = self.cfg
        n_pos, k = cfg.n_pos, cfg.record_every
        thin = k if self.record_block == 1 else 1
        rec = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:])[thin - 1::thin], rec)
        rec["t"] = (jnp.arange(n_pos, dtype=self.dtype)[k - 1::k] + 1) * (cfg.dt_att * cfg.ratio)
        return rec


def _nav_schedule(navigation: NavigationConfig | None, cfg: SimConfig):
    """None without an enabled navigation config, else (model, fix kinds, (gains (n_pos, 3, 3, 3),
    fix index (n_pos,))): the estimator's covariance and gains depend on the model and the tick
    only (navigation.covariance_step), so they are run once for the batch, before the scan."""
    if navigation is None or not navigation.enabled:
        return None
    m = navigation.build(cfg.jdtype)
    kinds, idx = navm.fix_schedule(m, cfg.n_pos)
    return m, kinds, (navm.gain_schedule(m, cfg.n_pos, cfg.jdtype), jnp.asarray(idx))


def _single(cfg: SimConfig, scfg: SensorConfig, p: VehicleParams, wc: WindCases,
            ctrl: ControllerStack, ref_tab: Reference, dist: Disturbance, key, x0: PlantState,
            nav=None, wind_features: WindFeatures | None = None):
    """Rollout of one plant/wind sample (vmapped by ``rollout``); ``nav``: None or the batch's
    navigation model and schedule (:func:`_nav_schedule`); ``wind_features``: see :func:`rollout`.

    Noise: counter-based Threefry draws (:mod:`sims.rng`) from this sample's key; stream 0 =
    attitude and rate noise and stream 1 = Dryden inputs at every attitude tick k, stream 2 =
    position and velocity noise at every position tick (position and velocity are measured at the
    position rate: only the position controller reads them). With a navigation model the
    position controller reads the navigation estimate instead (stream 3 = GPS/baro/IMU draws at
    every position tick, the GPS ones only on GPS ticks; stream 4 = initial sensor biases) and
    stream 2 is not drawn.
    """
    model, fixes, sched = (None, (), None) if nav is None else nav
    run = _SampleRun(cfg, scfg, p, wc, ctrl, dist, key_words(key),
                     (jnp.cos(wc.mean_dir), jnp.sin(wc.mean_dir)), model, nav_fixes=fixes,
                     wind_features=wind_features)
    if run.path_clock:
        run = replace(run, ref_tab=ref_tab)
    carry, rec = run.scan(run.init_carry(x0), ref_tab, sched)
    if rec is not None:
        rec = run.series(rec)
    metrics = carry.m.means()
    status = jnp.where((carry.status == 0) & (metrics["sat_fraction"] > cfg.max_sat_fraction),
                       STATUS_SATURATED, carry.status)
    return status, carry.fail_t, metrics, carry.x, rec


def rollout(params: VehicleParams, wind: WindCases, ctrl: ControllerStack, ref_tab: Reference,
            dist: Disturbance, cfg: SimConfig, key, sensors: SensorConfig = SensorConfig(),
            x0: PlantState | None = None, sample_ids=None, controller_batched: bool = False,
            navigation: NavigationConfig | None = None,
            wind_features: WindFeatures | None = None) -> RolloutResult:
    """Pure, differentiable batched rollout (no validation; call inside jit/grad).

    ``navigation`` (static; None or ``enabled = false``: the position loop reads true state plus
    the [sensors] white noise, as before): GPS/baro/IMU and the Kalman estimator of
    :mod:`sims.navigation` at the position rate feed both stacks' position loops.

    ``wind_features`` (static, :class:`sims.environment.wind.WindFeatures`): the optional wind
    terms (shear, gust, series) to trace; None: those ``wind`` has when its values are known here
    (outside jit), else all. A term left out must be zero in every case.

    ``ref_tab`` from :func:`reference_table`; ``key`` a PRNG key; sample ``i`` uses
    ``fold_in(key, sample_ids[i])`` so results do not depend on chunking. ``x0`` defaults to hover
    at the first reference position.
    """
    dtype = cfg.jdtype
    wind_features = WindFeatures.of(wind) if wind_features is None else wind_features
    params = params.astype(dtype)
    cast = lambda t: jax.tree_util.tree_map(  # noqa: E731
        lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, t)
    ctrl, dist, wind, ref_tab = cast(ctrl), cast(dist), cast(wind), cast(ref_tab)
    B = params.batch_size
    if x0 is None:
        pos0 = tuple(ref_tab.pos[0, i] for i in range(3))
        x0 = jax.vmap(lambda pp: hover_state(pp, pos=pos0, yaw=ref_tab.yaw[0], dtype=dtype))(params)
    ids = jnp.arange(B) if sample_ids is None else sample_ids
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(ids)
    nav = _nav_schedule(navigation, cfg)      # shared by the batch: outside the vmap
    f = lambda p, w, c, k, x: _single(cfg, sensors, p, w, c, ref_tab, dist, k, x, nav,  # noqa: E731
                                      wind_features)
    out = jax.vmap(f, in_axes=(0, 0, 0 if controller_batched else None, 0, 0))(
        params, wind, ctrl, keys, x0)
    return RolloutResult(*out)


def check_inputs(params: VehicleParams, wind: WindCases, cfg: SimConfig, dist: Disturbance,
                 navigation: NavigationConfig | None = None):
    """Host-side validation before any simulation (raises QFTInputError)."""
    cfg.validate()
    if navigation is not None:
        navigation.validate()
        require(not navigation.enabled or abs(navigation.rate_hz - cfg.pos_rate_hz) < 1e-9,
                "navigation.rate_hz", navigation.rate_hz,
                f"the position-loop rate sim.pos_rate_hz = {cfg.pos_rate_hz:g} Hz")
    validate_params(params)
    require(params.batch_size is not None, "params", "unbatched", "a leading batch axis (use make_params "
            "with arrays, or jax.tree_util.tree_map(lambda a: a[None], p))")
    require(wind.size == params.batch_size, "wind", wind.size,
            f"the same batch size as params ({params.batch_size}); use cross(params, wind)")
    for k, v in vars(wind).items():
        require(bool(np.all(np.isfinite(np.asarray(v)))), f"wind.{k}", "non-finite", "finite values")
    dist.validate()


_JIT_CACHE: dict = {}
MIN_SHARD = 128     # batches smaller than 2 x this run as one call


def n_workers(cfg: SimConfig) -> int:
    """Concurrent shards: ``cfg.workers``, or one per CPU core when 0."""
    return cfg.workers or os.cpu_count() or 1


def _nav_key(navigation):
    return navigation if navigation is not None and navigation.enabled else None


def _jitted(cfg: SimConfig, sensors: SensorConfig, controller_batched: bool, navigation=None,
            wind_features: WindFeatures = WindFeatures()):
    """One compiled rollout per static configuration (``workers`` does not change the program);
    ``wind_features``: the wind terms traced (:meth:`WindFeatures.of` the batch)."""
    navigation = _nav_key(navigation)
    key = (replace(cfg, workers=0), sensors, controller_batched, navigation, wind_features)
    fn = _JIT_CACHE.get(key)
    if fn is None:
        fn = jax.jit(lambda p, w, c, r, d, k, ids: rollout(p, w, c, r, d, cfg, k, sensors, None, ids,
                                                           controller_batched, navigation,
                                                           wind_features))
        _JIT_CACHE[key] = fn
    return fn


def _run_shards(fn, params, wind, ctrl, tab, dist, key, controller_batched, starts, size, B,
                workers, to_numpy, progress=None):
    """Run ``fn`` on equal-size shards [s, s + size) (the last one padded by repeating the final
    sample, so there is one compilation), ``workers`` at a time on a thread pool: XLA releases the
    GIL, so shards run on separate cores. Samples are independent (per-sample keys), so the result
    does not depend on the sharding."""
    def one(s):
        idx = np.minimum(np.arange(s, s + size), B - 1)
        take = lambda t: jax.tree_util.tree_map(lambda a: a[idx], t)  # noqa: E731
        r = fn(take(params), take(wind), take(ctrl) if controller_batched else ctrl, tab, dist, key,
               jnp.asarray(idx))
        n = min(size, B - s)
        return jax.tree_util.tree_map(lambda a: (np.asarray(a) if to_numpy else a)[:n], r)
    pool = ThreadPoolExecutor(max_workers=workers) if workers > 1 and len(starts) > 1 else None
    parts = []
    try:
        for s, r in zip(starts, pool.map(one, starts) if pool else map(one, starts)):
            parts.append(r)
            if progress is not None:
                progress(min(s + size, B), B)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    if len(parts) == 1:
        return parts[0]
    cat = np.concatenate if to_numpy else jnp.concatenate
    return jax.tree_util.tree_map(lambda *a: cat(a), *parts)


def simulate(params: VehicleParams, wind: WindCases, ctrl: ControllerStack, reference,
             dist: Disturbance | None = None, cfg: SimConfig = SimConfig(), key=None,
             sensors: SensorConfig = SensorConfig(), controller_batched: bool = False,
             navigation: NavigationConfig | None = None) -> RolloutResult:
    """Validate, then run the batched rollout (see module docstring), split into one shard per
    worker (``cfg.workers``) run concurrently; returns JAX arrays. ``navigation``: see
    :func:`rollout`."""
    dist = Disturbance() if dist is None else dist
    check_inputs(params, wind, cfg, dist, navigation)
    key = jax.random.key(0) if key is None else key
    tab = reference_table(reference, cfg)
    fn = _jitted(cfg, sensors, controller_batched, navigation, WindFeatures.of(wind))
    B = params.batch_size
    assert B is not None       # check_inputs requires a leading batch axis
    n = max(1, min(n_workers(cfg), B // MIN_SHARD))
    if n == 1:
        return fn(params, wind, ctrl, tab, dist, key, jnp.arange(B))
    size = -(-B // n)
    return _run_shards(fn, params, wind, ctrl, tab, dist, key, controller_batched,
                       list(range(0, B, size)), size, B, n, to_numpy=False)


def simulate_chunked(params: VehicleParams, wind: WindCases, ctrl: ControllerStack, reference,
                     dist: Disturbance | None = None, cfg: SimConfig = SimConfig(), key=None,
                     sensors: SensorConfig = SensorConfig(), progress=None,
                     navigation: NavigationConfig | None = None) -> RolloutResult:
    """Run B samples in chunks of ``cfg.chunk_size`` (last chunk padded, one compilation), up to
    ``cfg.workers`` chunks at a time, returning numpy results; memory is bounded by the chunk size
    times the number of workers. Time series are not kept (record_every = 0). ``progress(done,
    total)`` is called in order as chunks finish."""
    dist = Disturbance() if dist is None else dist
    cfg = replace(cfg, record_every=0)
    check_inputs(params, wind, cfg, dist, navigation)
    key = jax.random.key(0) if key is None else key
    tab = reference_table(reference, cfg)
    B = params.batch_size
    assert B is not None       # check_inputs requires a leading batch axis
    C = min(cfg.chunk_size, B)
    fn = _jitted(cfg, sensors, False, navigation, WindFeatures.of(wind))
    return _run_shards(fn, params, wind, ctrl, tab, dist, key, False, list(range(0, B, C)), C, B,
                       n_workers(cfg), to_numpy=True, progress=progress)


def status_counts(status) -> dict:
    s = np.asarray(status)
    return {name: int(np.sum(s == code)) for code, name in STATUS_NAMES.items()}


def masked_mean(values, status):
    """Mean over samples with status ok (NaN-free by construction); returns (mean, n_ok)."""
    ok = np.asarray(status) == STATUS_OK
    v = np.asarray(values)
    n = int(ok.sum())
    return (v[ok].mean(axis=0) if n else np.full(v.shape[1:], np.nan)), n
