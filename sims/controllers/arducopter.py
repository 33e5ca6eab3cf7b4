"""ArduCopter 4.x attitude and position controllers "as shipped", as pure JAX controllers.

Parameters are an :class:`~sims.controllers.ardu_params.ArduCopterParams` pytree (fields named
as ArduPilot names them, in ArduPilot units: cdeg, cm, cm/s², normalised motor units), every value
a leaf; conversions to SI happen inside ``step``. The firmware read is ArduPilot master (2025);
file and function names below refer to it.

Attitude (``ArduAttitudeController.step``, one call per 400 Hz fast-loop tick). The fast loop
(ArduCopter/Copter.cpp ``scheduler_tasks``) runs ``run_rate_controller_main`` (the rate PIDs) and
``motors_output_main`` *before* ``update_flight_mode`` (position controller, then the attitude /
angle controller that writes the new body-rate target), so one ``step`` is, in this order:
  rate loop       AC_AttitudeControl_Multi::rate_controller_run_dt: AC_PID (P, I, D, IMAX,
                  FLTT/FLTE/FLTD, FF) on body rates with the body-rate target the angle loop
                  produced on the *previous* tick (zero on the first tick, as the firmware's
                  ``_ang_vel_body_rads`` starts); output in normalised motor units [-1, 1].
  input shaping   AC_AttitudeControl::input_euler_angle_roll_pitch_euler_rate_yaw_rad. FF enabled
                  (ATC_RATE_FF_ENAB = 1): rate_ff = input_shaping_angle(sp - att_target, ATC_INPUT_TC,
                  accel_max) (the sqrt controller with P = 1/TC, then the change of the feed-forward
                  rate limited to accel_max·dt, ATC_ACCEL_R/P_MAX cdeg/s² → rad/s²); yaw: the rate
                  setpoint slewed by ATC_ACCEL_Y_MAX; the target attitude integrates the shaped rate
                  (``update_attitude_target`` at the start of the next call). FF disabled: the
                  roll/pitch target *is* the setpoint and the yaw target integrates the yaw-rate
                  setpoint, both before the angle loop of the same call; no feed-forward.
  angle loop      AC_AttitudeControl::update_ang_vel_target_from_att_error: rate_target =
                  sqrt_controller(att_target - att, ATC_ANG_*_P, clamp(accel_max/2, 40°/s²,
                  720°/s²) (yaw 10°/s², 120°/s²)), plain P when accel_max is 0; plus the shaped
                  rate feed-forward (Euler rates → body rates). Stored for the next tick's rate loop.
  output          torque = rate-PID output × the frame's full-command torque (:mod:`.limits`),
                  clipped to ±1 (the motor mixer's range); the PID ``limit`` flag is the previous
                  tick's saturation (the motors' ``limit.roll/pitch/yaw`` from the last output).

Position (``ArduPositionController.step``; AC_PosControl::update_NE_controller then
update_U_controller, the order of ModeAuto::wp_run):
  xy: vel_target = AC_P_2D sqrt_controller(pos error, PSC_POSXY_P, WPNAV_ACCEL, dt = 0), its
      length limited to WPNAV_SPEED (AC_P_2D error limit from set_correction_speed_accel_NE), plus
      the reference velocity; accel = AC_PID_2D(vel_target, vel; PSC_VELXY_P/I/D/FF, IMAX as the
      integrator vector's length, FLTE/FLTD 5 Hz) + reference acceleration. AC_PID_2D::update_i
      gets the previous tick's limit vector (``_limit_vector_neu``: the unlimited acceleration
      when it was limited, else 0): an integrator change pointing along it (ΔI·limit > 0) may turn
      the integrator but not lengthen it. The acceleration is then limited by ``limit_accel_xy``
      (AP_Math/control.cpp) along the *reference* (desired) velocity: the cross-track part is
      kept up to the limit, the along-track part shortened to what remains (plain length limit
      when the reference velocity is zero). Limit g·tan(lean max), lean max =
      min(ANGLE_MAX, althold lean limit): AC_AttitudeControl_Multi::update_althold_lean_angle_max,
      acos(throttle/0.8) low-passed with ATC_ANG_LIM_TC, floor 10°, from the previous tick's
      throttle (seeded from the hover throttle). Lean angles by the exact inverse of the thrust
      direction for this simulator's frames (pitch tilts thrust to +x, roll to -y):
      pitch = atan(a_fwd/g), roll = atan(-a_left·cos(pitch)/g) (accel_NE_mss_to_lean_angles_rad).
  z:  vel_target = AC_P_1D sqrt_controller(z error, PSC_POSZ_P, WPNAV_ACCEL_Z, dt = 0) clipped to
      [-WPNAV_SPEED_DN, WPNAV_SPEED_UP] (the correction only: set_correction_speed_accel_U), plus
      the reference velocity; accel_target = AC_PID_Basic(vel_target, vel; PSC_VELZ_P/I/D/FF/IMAX,
      FLTE 5 Hz, FLTD 5 Hz; the integrator may not grow down while the throttle is at its lower
      limit nor up at its upper limit) + reference acceleration; throttle = AC_PID(accel_target,
      accel; PSC_ACCZ_*) (cm/s² in, ×0.001 → throttle; IMAX raised to hover throttle × 1000 when
      smaller) + hover throttle; angle boost (AC_AttitudeControl_Multi::get_throttle_boosted)
      1/clamp(cosφcosθ, 0.1, 1)·clamp(10·cosφcosθ, 0, 1); the motors' 2 Hz throttle low-pass
      (POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ); thrust = throttle × 4·f_max.
      The vertical acceleration is ``Observation.acc[2]`` (the navigation model's bias-corrected
      IMU acceleration, as AC_PosControl::get_measured_accel_U_mss reads the AHRS's) when the
      observation carries one, else the backward difference of the observed vertical velocity;
      the 20 Hz ACCZ error filter smooths it.
  Hover throttle: the learned value m_nominal·g/(4·f_max) (MOT_HOVER_LEARN), not the 0.35 default.

Handled outside this module:
  * loop rates (sims/rollout/): ArduCopter runs both controllers in the 400 Hz fast loop; the
    rollout calls ``ArduAttitudeController.step`` every tick and ``ArduPositionController.step``
    every tick for this stack, with ``dt`` the tick. The rate at which the navigation estimate
    (position, velocity, acceleration in ``Observation``) is updated, and its errors, are the
    rollout's navigation model.
  * the S-curve clock (AC_WPNav::advance_wp_target_along_track's ``_track_dt_scalar``): this
    module computes the rate (``path_clock_rate``, from the last tick's limited position error and
    reference velocity); the rollout advances the reference's clock by it and reads the reference
    table there, so the position error and the metrics are against the target the firmware would
    log (PSC target), which runs behind the planned S-curve when the vehicle lags. ``vel_dt_scalar``
    (pause, terrain following) is 1, as in a plain AUTO mission.
  * the IMU's gyro / accelerometer low-pass filters (INS_GYRO_FILTER / INS_ACCEL_FILTER, 20 Hz
    two-pole, AP_InertialSensor) are the sensor model's (sims/sensors.py): ``Observation.rates``
    and ``.acc`` arrive filtered.

Remaining differences from the firmware (not modelled):
  * Euler attitude instead of quaternions (AC_AttitudeControl): per-axis Euler target and errors
    (wrapped yaw) instead of thrust_heading_rotation_angles' thrust-vector + heading split; the
    feed-forward is not rotated target → body (attitude_controller_run_quat); the target
    integrates Euler rates instead of update_attitude_target's quaternion step; identical to
    first order in the attitude error.
  * the position-controlled modes (ModeAuto::wp_run, ModeGuided) call
    input_thrust_vector_heading (input shaping on the thrust-vector error in the target frame,
    heading held by angle); this model uses input_euler_angle_roll_pitch_euler_rate_yaw with a
    yaw-rate setpoint (the AltHold / PosHold / ZigZag path); the same to first order at small lean.
  * euler_accel_limit (the body acceleration limits mapped onto Euler axes at the target
    attitude; the identity at level) is not applied.
  * ATC_RATE_R/P/Y_MAX (ang_vel_limit; 0 = off by default) are not modelled, nor ATC_SLEW_YAW
    (the heading slew of the thrust-vector path); the yaw rate shaping time constant
    (set_yaw_rate_tc) is 0; PSC_ANGLE_MAX is its default 0 (= ANGLE_MAX); the althold lean limit
    takes the throttle thrust maximum (battery current limiting) as 1.
  * the heading-error limit of thrust_heading_rotation_angles (inv_sqrt_controller of the yaw
    rate P, ≤ 45°) and the yaw feed-forward fade above a 30° thrust error
    (attitude_controller_run_quat) are not modelled.
  * relax_attitude_controllers seeds the feed-forward with the gyro rate on mode entry; here the
    first tick's feed-forward is zero (the same when starting at rest).
  * AC_PID extras of the rate and ACCZ loops (SMAX slew limiting, PDMX, D_FF, notch filters),
    throttle-gain boost (update_throttle_gain_boost), landed gain reduction, system-ID inputs.
  * the mixer: AP_MotorsMatrix::output_armed_stabilizing (throttle/RPY priority, THR_MIX_*,
    MOT_THST_EXPO, MOT_SPIN_*, battery compensation) is sims/'s own mixer; the motor limit flags
    are approximated by |demand| ≥ 1 (rate loop) and the filtered throttle at 0 or 1 (z loop).
  * throttle timing: update_flight_mode sets the throttle after motors_output_main, so the
    firmware's motors see the position controller's throttle one fast-loop tick later (the
    rate loop's torque is not delayed); the rollout applies the thrust in the same tick. The
    motors' throttle filter (AP_MotorsMulticopter::update_throttle_filter) runs here at the
    position controller's rate. The angle boost uses the current tilt, not the previous tick's
    ``_thrust_angle_rad``.
  * AC_P_1D / AC_P_2D also drag the position target to within the error limit of the vehicle
    (``target = measurement + error``), i.e. they modify the desired path; here the reference is
    not modified (only the correction is limited).
  * controller initialisation (init_NE_controller / init_U_controller) seeds the integrators from
    the current lean angles and throttle; here they start at zero (the same at a level hover).
  * AC_PosControl's path shaping (input_pos_vel_accel, jerk limits PSC_JERK_*, overspeed gain,
    terrain, EKF-reset handling, offsets, calculate_yaw_and_rate_yaw) is the reference generator's
    (sims/scurve.py, sims/trajectory), not this module's; AHRS control scaling is 1.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar

import jax
import jax.numpy as jnp

from sims.controllers.ac_pid import (
    PID2DGains,
    PID2DState,
    PIDBasicGains,
    PIDBasicState,
    PIDGains,
    PIDState,
    pid2d_init,
    pid2d_step,
    pid_basic_init,
    pid_basic_step,
    pid_init,
    pid_step,
)

# the parameter type, its presets and the .param parser (re-exported here: see __all__)
from sims.controllers.ardu_params import (
    ARDUCOPTER_DEFAULT,
    IRIS_PLUS,
    PRESETS,
    ArduCopterParams,
    make_params,
    param_value,
    parse_param_text,
)
from sims.controllers.arducopter_config import ArduCopterConfig  # the [arducopter] section (no JAX)
from sims.controllers.base import AttitudeSetpoint, Observation, Reference
from sims.controllers.discrete import (
    inv_sqrt_controller,
    limit_accel_xy,
    limit_length,
    lowpass_alpha,
    match_dtypes,
    safe_norm,
    sqrt_controller,
)
from sims.controllers.limits import GRAVITY_MSS, RECON, authority

CDEG = math.pi / 18000.0       # centi-degree → rad
# AC_ATTITUDE_ACCEL_{RP,Y}_CONTROLLER_{MIN,MAX}_RADSS (40°/720° roll/pitch, 10°/120° yaw per s²)
ACC_CTRL_MIN = tuple(math.radians(v) for v in (40.0, 40.0, 10.0))
ACC_CTRL_MAX = tuple(math.radians(v) for v in (720.0, 720.0, 120.0))
# AC_AttitudeControl.cpp: AC_ATTITUDE_CONTROL_ANGLE_LIMIT_MIN (10°, Copter) and
# AC_ATTITUDE_CONTROL_ANGLE_LIMIT_THROTTLE_MAX (0.8) of update_althold_lean_angle_max
ALTHOLD_LEAN_MIN = math.radians(10.0)
ALTHOLD_THR_MAX = 0.8

def _pid(P, ax, scale=1.0, imax_scale=1.0):
    g = lambda k: getattr(P, f"{ax}_{k}")  # noqa: E731
    return PIDGains(g("P") * scale, g("I") * scale, g("D") * scale, g("IMAX") * imax_scale,
                    g("FLTT"), g("FLTE"), g("FLTD"), g("FF") * scale)


def _wrap_pi(a):
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ArduAttitudeState:
    """State of :class:`ArduAttitudeController` (axes roll, pitch, yaw)."""

    att_target: jax.Array   # (3,) attitude target for the next call (update_attitude_target done), rad
    rate_ff: jax.Array      # (3,) shaped Euler-rate feed-forward, rad/s
    rate_target: jax.Array  # (3,) body-rate target of the last angle-loop run (next rate loop), rad/s
    started: jax.Array      # () bool: False until the first tick (target snaps to the attitude)
    pids: tuple             # three PIDState: rate PIDs roll, pitch, yaw
    sat: jax.Array          # (3,) bool: rate-PID output saturated on the last tick


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ArduPositionState:
    """State of :class:`ArduPositionController` (SI units: m/s, m/s²)."""

    velxy: PID2DState       # horizontal velocity AC_PID_2D
    limit_xy: jax.Array     # (2,) limit vector: last tick's unlimited accel target if limited, else 0
    velz: PIDBasicState     # vertical velocity AC_PID_Basic
    accz: PIDState          # vertical-acceleration AC_PID
    started: jax.Array      # () bool: False until the first tick (filter reset)
    vz_prev: jax.Array      # () previous observed vertical velocity, m/s
    thr_lower: jax.Array    # () bool: throttle at its lower limit on the last tick
    thr_upper: jax.Array    # () bool: throttle at its upper limit on the last tick
    thr_f: jax.Array        # () low-passed throttle (motors' 2 Hz filter)
    lean_max: jax.Array     # () althold lean-angle limit (filtered), rad
    track_err: jax.Array    # (3,) position error of the last tick, limited as AC_P_2D/AC_P_1D
                            # limit it (get_pos_error_NEU), m
    vel_desired: jax.Array  # (3,) reference velocity of the last tick (get_vel_desired_NEU), m/s
    track_scalar: jax.Array  # () AC_WPNav::_track_dt_scalar: the S-curve clock's rate (1 = real time)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ArduAttitudeController:
    """ArduCopter attitude + rate controller. params: ArduPilot parameters; torque_max_nm (3,)."""

    params: ArduCopterParams
    torque_max_nm: jax.Array

    @staticmethod
    def make(params: ArduCopterParams | None = None,
             vehicle: dict | None = None) -> "ArduAttitudeController":
        auth = authority(**{**RECON, **(vehicle or {})})
        return ArduAttitudeController(params if params is not None else make_params(),
                                      jnp.asarray(auth["torque_max_nm"], dtype=float))

    def init(self) -> ArduAttitudeState:
        z = jnp.zeros(3)
        return ArduAttitudeState(att_target=z, rate_ff=z, rate_target=z,
                                 started=jnp.zeros((), bool),
                                 pids=tuple(pid_init() for _ in range(3)), sat=jnp.zeros(3, bool))

    def step(self, state: ArduAttitudeState, obs: Observation, sp: AttitudeSetpoint, dt: float):
        P = self.params
        dtype = jnp.result_type(obs.euler)
        # --- rate loop first (run_rate_controller_main precedes update_flight_mode): the PIDs act
        # on the body-rate target of the previous tick's angle loop
        outs, pids = [], []
        for i, ax in enumerate(("ATC_RAT_RLL", "ATC_RAT_PIT", "ATC_RAT_YAW")):
            o, s = pid_step(_pid(P, ax), state.pids[i], state.rate_target[i], obs.rates[i], dt,
                            limit=state.sat[i])
            outs.append(o)
            pids.append(s)
        out = jnp.stack(outs)
        torques = jnp.clip(out, -1.0, 1.0) * self.torque_max_nm
        # --- attitude controller (input_euler_angle_roll_pitch_euler_rate_yaw_rad)
        att = obs.euler
        started = state.started
        tgt = jnp.where(started, state.att_target, att)
        rate_ff = jnp.where(started, state.rate_ff, jnp.zeros_like(state.rate_ff))
        acc = jnp.stack([P.ATC_ACCEL_R_MAX, P.ATC_ACCEL_P_MAX, P.ATC_ACCEL_Y_MAX]) * CDEG
        tc = jnp.maximum(P.ATC_INPUT_TC, 0.01)
        ff_on = P.ATC_RATE_FF_ENAB > 0.5
        yaw_rate = jnp.asarray(sp.yaw_rate)[None]
        # FF enabled: input shaping (roll, pitch: angle; yaw: rate) towards the setpoint
        sp_rp = jnp.stack([sp.roll, sp.pitch])
        want = sqrt_controller(_wrap_pi(sp_rp - tgt[:2]), 1.0 / tc, acc[:2], dt)
        want = jnp.concatenate([want, yaw_rate])
        shaped = jnp.where(acc > 0, jnp.clip(want, rate_ff - acc * dt, rate_ff + acc * dt), want)
        new_ff = jnp.where(ff_on, shaped, 0.0)
        # FF disabled: the target is the setpoint (yaw integrates the rate), before the angle loop
        snap = jnp.concatenate([sp_rp, tgt[2:] + yaw_rate * dt])
        tgt = jnp.where(ff_on, tgt, snap)
        # angle loop (attitude_controller_run_quat): sqrt controller on the attitude error (plain P
        # when the acceleration limit is 0), plus the shaped rate feed-forward
        angp = jnp.stack([P.ATC_ANG_RLL_P, P.ATC_ANG_PIT_P, P.ATC_ANG_YAW_P])
        lim = jnp.clip(acc / 2, jnp.asarray(ACC_CTRL_MIN, acc.dtype),
                       jnp.asarray(ACC_CTRL_MAX, acc.dtype))
        err = _wrap_pi(tgt - att)
        fb = jnp.where(acc > 0, sqrt_controller(err, angp, jnp.where(acc > 0, lim, 0.0), dt),
                       angp * err)
        rate_target = fb + _euler_rates_to_body(tgt, new_ff)
        # the next call's update_attitude_target: integrate the shaped rate
        tgt = tgt + new_ff * dt
        tgt = tgt.at[2].set(_wrap_pi(tgt[2]))
        new = ArduAttitudeState(att_target=tgt, rate_ff=new_ff, rate_target=rate_target,
                                started=jnp.ones((), bool), pids=tuple(pids),
                                sat=jnp.abs(out) >= 1.0)
        return torques.astype(dtype), match_dtypes(new, state)


def _euler_rates_to_body(eu, de):
    phi, th = eu[0], eu[1]
    p = de[0] - jnp.sin(th) * de[2]
    q = jnp.cos(phi) * de[1] + jnp.sin(phi) * jnp.cos(th) * de[2]
    r = -jnp.sin(phi) * de[1] + jnp.cos(phi) * jnp.cos(th) * de[2]
    return jnp.stack([p, q, r])


def _sqrt_controller_vec(err, p, lim, dt):
    """AP_Math ``sqrt_controller(Vector2f)``: the scalar sqrt controller on the error's length,
    along the error (zero for a zero error)."""
    n = safe_norm(err)
    nz = n > 0
    return err / jnp.where(nz, n, 1.0) * jnp.where(nz, sqrt_controller(n, p, lim, dt), 0.0)


def _accel_xy_to_lean(a, yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    a_fwd = c * a[0] + s * a[1]
    a_left = -s * a[0] + c * a[1]
    pitch = jnp.arctan(a_fwd / GRAVITY_MSS)
    roll = jnp.arctan(-a_left * jnp.cos(pitch) / GRAVITY_MSS)
    return roll, pitch


def accel_to_lean(a_world_xy, yaw, lean_max_rad):
    """Lean angles (roll, pitch) rad producing horizontal acceleration ``a`` (m/s²) at heading yaw.

    Exact for thrust along body z with ZYX Euler in this simulator's z-up frames: in the heading
    frame a_fwd = g·tanθ, a_left = -g·tanφ/cosθ. The acceleration is first length-limited to
    g·tan(lean) (the controller uses :func:`limit_accel_xy` instead). Returns (roll, pitch,
    limited).
    """
    a, limited = limit_length(a_world_xy, GRAVITY_MSS * jnp.tan(lean_max_rad))
    roll, pitch = _accel_xy_to_lean(a, yaw)
    return roll, pitch, limited


def _althold_lean_raw(thr_in):
    """acos(throttle / 0.8) (update_althold_lean_angle_max, thrust max 1), safe at the ends."""
    x = jnp.clip(thr_in / ALTHOLD_THR_MAX, 0.0, 1.0)
    inner = x < 1.0
    return jnp.where(inner, jnp.arccos(jnp.where(inner, x, 0.5)), 0.0)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ArduPositionController:
    """ArduCopter AC_PosControl (xy and z). thr_hover, thrust_max_n from the vehicle (see module)."""

    # AC_PosControl runs in update_flight_mode, a 400 Hz fast task: the rollout (sims/rollout/)
    # steps a position controller with this flag at every attitude tick
    runs_every_attitude_tick: ClassVar[bool] = True
    reads_acceleration: ClassVar[bool] = True      # Observation.acc (the ACCZ loop)
    # AC_WPNav's track_dt_scalar: the rollout advances the reference's clock by path_clock_rate
    advances_path_clock: ClassVar[bool] = True

    params: ArduCopterParams
    thr_hover: jax.Array
    thrust_max_n: jax.Array
    throttle_cutoff_hz: jax.Array    # POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ (2 Hz, a firmware constant)

    @staticmethod
    def make(params: ArduCopterParams | None = None,
             vehicle: dict | None = None) -> "ArduPositionController":
        auth = authority(**{**RECON, **(vehicle or {})})
        return ArduPositionController(params if params is not None else make_params(),
                                      jnp.asarray(auth["thr_hover"], dtype=float),
                                      jnp.asarray(auth["thrust_max_n"], dtype=float),
                                      jnp.asarray(2.0))

    def init(self) -> ArduPositionState:
        f = jnp.zeros((), bool)
        return ArduPositionState(velxy=pid2d_init(), limit_xy=jnp.zeros(2), velz=pid_basic_init(),
                                 accz=pid_init(), started=f, vz_prev=jnp.zeros(()), thr_lower=f,
                                 thr_upper=f, thr_f=jnp.zeros(()), lean_max=jnp.zeros(()),
                                 track_err=jnp.zeros(3), vel_desired=jnp.zeros(3),
                                 track_scalar=jnp.ones(()))

    def path_clock_rate(self, state: ArduPositionState, obs: Observation, dt: float):
        """AC_WPNav::advance_wp_target_along_track: the rate (0-1) at which the S-curve's clock
        advances this tick, and the new state. Along the last reference velocity's direction d,
        raw = clamp(0.05 + (v·d - PSC_POSXY_P·e·d) / |v_ref|, 0, 1) (1 while the reference is at
        rest), with e the last tick's limited position error and v this tick's velocity estimate;
        the rate follows raw with the time constant WPNAV_ACCEL/WPNAV_JERK (1 s when the jerk is
        0). The rollout (sims/rollout/) reads the reference at the clock it advances by
        rate·dt; as in the firmware the reference velocity and acceleration are not scaled."""
        P = self.params
        vt = state.vel_desired
        n = safe_norm(vt)
        moving = n > 0
        n_s = jnp.where(moving, n, 1.0)
        d = vt / n_s
        e = jnp.sum(state.track_err * d)
        v = jnp.sum(obs.vel * d)
        raw = jnp.where(moving, jnp.clip(0.05 + (v - P.PSC_POSXY_P * e) / n_s, 0.0, 1.0), 1.0)
        jerk = P.WPNAV_JERK
        tc = jnp.where(jerk > 0, P.WPNAV_ACCEL / 100.0 / jnp.where(jerk > 0, jerk, 1.0), 1.0)
        rate = state.track_scalar + (raw - state.track_scalar) * (dt / tc)
        new = replace(state, track_scalar=rate)
        return rate.astype(jnp.result_type(obs.vel)), match_dtypes(new, state)

    def step(self, state: ArduPositionState, obs: Observation, ref: Reference, dt: float):
        P = self.params
        pos, vel = obs.pos, obs.vel
        rpos, rvel, racc = ref.pos, ref.vel, ref.acc
        started = state.started
        # --- horizontal (update_NE_controller): AC_P_2D -> AC_PID_2D -> limit_accel_xy -> lean
        # AC_P_2D limits the error to inv_sqrt_controller(speed, P, accel) (set_limits), which
        # limits the correction's length to WPNAV_SPEED
        err_xy, _ = limit_length(rpos[:2] - pos[:2], inv_sqrt_controller(
            P.WPNAV_SPEED / 100.0, P.PSC_POSXY_P, P.WPNAV_ACCEL / 100.0))
        vcorr = _sqrt_controller_vec(err_xy, P.PSC_POSXY_P, P.WPNAV_ACCEL / 100.0, None)
        vcorr, _ = limit_length(vcorr, P.WPNAV_SPEED / 100.0)
        # AC_PID_2D in cm/s -> cm/s² (×0.01): in m/s the gains are unchanged, IMAX ×0.01
        gxy = PID2DGains(P.PSC_VELXY_P, P.PSC_VELXY_I, P.PSC_VELXY_D, P.PSC_VELXY_FF,
                         P.PSC_VELXY_IMAX / 100.0, P.PSC_VELXY_FLTE, P.PSC_VELXY_FLTD)
        acc_pid, velxy = pid2d_step(gxy, state.velxy, vcorr + rvel[:2], vel[:2], dt,
                                    state.limit_xy)
        acc_xy = acc_pid + racc[:2]
        # lean limit: min(ANGLE_MAX, althold lean angle of the previous tick's throttle)
        althold = jnp.where(started, state.lean_max, _althold_lean_raw(self.thr_hover))
        lean_max = jnp.minimum(jnp.maximum(althold, ALTHOLD_LEAN_MIN), P.ANGLE_MAX * CDEG)
        acc_lim, limited = limit_accel_xy(rvel[:2], acc_xy, GRAVITY_MSS * jnp.tan(lean_max))
        limit_xy = jnp.where(limited, acc_xy, jnp.zeros_like(acc_xy))
        roll, pitch = _accel_xy_to_lean(acc_lim, obs.euler[2])
        # --- vertical (update_U_controller): AC_P_1D -> AC_PID_Basic -> AC_PID (ACCZ) -> throttle
        # AC_P_1D: error within [inv_sqrt(-speed down), inv_sqrt(speed up)] (set_limits)
        err_z = jnp.clip(rpos[2] - pos[2],
                         inv_sqrt_controller(-P.WPNAV_SPEED_DN / 100.0, P.PSC_POSZ_P,
                                             P.WPNAV_ACCEL_Z / 100.0),
                         inv_sqrt_controller(P.WPNAV_SPEED_UP / 100.0, P.PSC_POSZ_P,
                                             P.WPNAV_ACCEL_Z / 100.0))
        vz_c = sqrt_controller(err_z, P.PSC_POSZ_P, P.WPNAV_ACCEL_Z / 100.0, None)
        vz_c = jnp.clip(vz_c, -P.WPNAV_SPEED_DN / 100.0, P.WPNAV_SPEED_UP / 100.0)
        gz = PIDBasicGains(P.PSC_VELZ_P, P.PSC_VELZ_I, P.PSC_VELZ_D, P.PSC_VELZ_FF,
                           P.PSC_VELZ_IMAX / 100.0, P.PSC_VELZ_FLTE, P.PSC_VELZ_FLTD)
        az_pid, velz = pid_basic_step(gz, state.velz, vz_c + rvel[2], vel[2], dt,
                                      limit_neg=state.thr_lower, limit_pos=state.thr_upper)
        az_t = az_pid + racc[2]
        if obs.acc is None:        # no accelerometer in the observation: differentiate velocity
            az_meas = jnp.where(started, (vel[2] - state.vz_prev) / dt, 0.0)
        else:                      # AC_PosControl: the AHRS (EKF) vertical acceleration
            az_meas = obs.acc[2]
        # AC_PID_ACCZ works in cm/s² with output ×0.001: in m/s² the gains scale by 0.1; IMAX is
        # raised to the hover throttle (×1000) when smaller
        imax = jnp.maximum(P.PSC_ACCZ_IMAX, self.thr_hover * 1000.0) * 0.001
        g = PIDGains(P.PSC_ACCZ_P * 0.1, P.PSC_ACCZ_I * 0.1, P.PSC_ACCZ_D * 0.1,
                     imax, P.PSC_ACCZ_FLTT, P.PSC_ACCZ_FLTE,
                     P.PSC_ACCZ_FLTD, jnp.zeros_like(P.PSC_ACCZ_P))
        thr_pid, accz = pid_step(g, state.accz, az_t, az_meas, dt,
                                 limit=state.thr_lower | state.thr_upper)
        thr = thr_pid + self.thr_hover
        # set_throttle_out: althold lean limit, angle boost, then the motors' throttle filter
        a_lim = dt / (dt + jnp.maximum(P.ATC_ANG_LIM_TC, 0.0))
        lean_next = althold + a_lim * (_althold_lean_raw(thr) - althold)
        cos_tilt = jnp.cos(obs.euler[0]) * jnp.cos(obs.euler[1])
        boost = 1.0 / jnp.clip(cos_tilt, 0.1, 1.0) * jnp.clip(10.0 * cos_tilt, 0.0, 1.0)
        thr_b = thr * boost
        a_thr = lowpass_alpha(dt, self.throttle_cutoff_hz)     # motors' throttle filter
        thr_f = jnp.where(started, state.thr_f + a_thr * (thr_b - state.thr_f), thr_b)
        thr_out = jnp.clip(thr_f, 0.0, 1.0)
        dtype = jnp.result_type(obs.pos)
        sp = AttitudeSetpoint(roll=roll.astype(dtype), pitch=pitch.astype(dtype),
                              yaw_rate=jnp.zeros((), dtype),
                              thrust=(thr_out * self.thrust_max_n).astype(dtype))
        new = ArduPositionState(velxy=velxy, limit_xy=limit_xy, velz=velz, accz=accz,
                                started=jnp.ones((), bool), vz_prev=vel[2],
                                thr_lower=thr_f <= 0.0, thr_upper=thr_f >= 1.0, thr_f=thr_f,
                                lean_max=lean_next, track_err=jnp.concatenate([err_xy, err_z[None]]),
                                vel_desired=rvel, track_scalar=state.track_scalar)
        return sp, match_dtypes(new, state)


def from_config(cfg: "ArduCopterConfig | None" = None, vehicle: dict | None = None):
    """(position, attitude) controllers of a typed ``[arducopter]`` section."""
    params = (cfg or ArduCopterConfig()).params()
    return ArduPositionController.make(params, vehicle), ArduAttitudeController.make(params, vehicle)


__all__ = ["ARDUCOPTER_DEFAULT", "CDEG", "IRIS_PLUS", "PRESETS", "ArduAttitudeController",
           "ArduAttitudeState", "ArduCopterConfig", "ArduCopterParams", "ArduPositionController",
           "ArduPositionState", "accel_to_lean", "from_config", "make_params", "param_value",
           "parse_param_text"]
