"""The tick loop of one plant/wind sample (:class:`SampleRun`): sensors, navigation, the
position controller at its rate, the attitude controller, mixer and plant at every attitude tick,
the health check that freezes a failed sample, the metric sums and the recorded series."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import jax
import jax.numpy as jnp

from sims import navigation as navm
from sims.controllers.base import AttitudeSetpoint, Observation, Reference
from sims.environment.disturbances import Disturbance
from sims.environment.wind import N_DRYDEN, WindCases, WindFeatures, dryden_step, wind_at
from sims.rng import normals
from sims.rollout.carry import Health, ImuCarry, MetricSums, NavCarry, RolloutCarry, select
from sims.rollout.reference import reference_at
from sims.rollout.results import STATUS_ATTITUDE, STATUS_NONFINITE, STATUS_POSITION, ControllerStack
from sims.sensors import SensorConfig, lowpass2p_coeffs, lowpass2p_reset, lowpass2p_step, sense
from sims.sim_config import SimConfig
from sims.vehicle.dynamics import Env, PlantState, euler_from_quat
from sims.vehicle.integrators import integrate_tick
from sims.vehicle.mixer import mix
from sims.vehicle.params import GRAVITY, VehicleParams


@dataclass(frozen=True)
class SampleRun:
    """One plant/wind sample's closed loop: the pieces ``single`` scans (plain Python object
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
        return replace(c, path_t=tau, pos_s=select(live, pos_s, c.pos_s)), \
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
        return select(ref.use_attitude_ref, sp_att, sp_pos)

    def plant_step(self, c: RolloutCarry, cmd, t) -> PlantState:
        """Integrate the plant over one attitude tick with the rotor commands held."""
        cfg = self.cfg
        wind = wind_at(self.wc, c.dry, t, c.x.pos[2], turbulence=cfg.turbulence, dir_cs=self.dir_cs,
                       features=self.wind_features)
        fw, tb, pfw, pb = self.dist.terms(t)
        return integrate_tick(self.p, c.x, cmd, Env(wind, fw, tb, pfw, pb), cfg.dt_att, cfg.substeps,
                              self.gimbal, cfg.gimbal_friction, unroll=cfg.unroll, method=cfg.integrator)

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
        out = replace(c, x=select(live, xn, c.x), eu=select(live, h.eu, c.eu),
                      filt=select(live, filt, c.filt), att_s=select(live, att_s, c.att_s),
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
        return replace(c, sp=select(live, sp_new, c.sp), pos_s=select(live, pos_s, c.pos_s))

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
