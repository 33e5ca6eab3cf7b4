"""ArduCopter 4.x attitude and position controllers "as shipped", as pure JAX controllers.

Parameters live in a dict pytree keyed by ArduPilot names, in ArduPilot units (cdeg, cm, cm/s²,
normalised motor units), every value a leaf; conversions to SI happen inside ``step``.

Attitude (``ArduAttitudeController``, 400 Hz; AC_AttitudeControl_Multi):
  input shaping   rate_ff = input_shaping_angle(sp - att_target, ATC_INPUT_TC, accel_max): the
                  sqrt controller with P = 1/TC, then the change of the feed-forward rate limited
                  to accel_max·dt (ATC_ACCEL_R/P_MAX cdeg/s² → rad/s²); yaw: the rate setpoint
                  shaped by ATC_ACCEL_Y_MAX; the target attitude integrates the shaped rate.
  angle loop      rate_target = sqrt_controller(att_target - att, ATC_ANG_*_P,
                  clamp(accel_max/2, 40°/s², 720°/s²)) + rate_ff (Euler rates → body rates).
  rate loop       AC_PID (P, I, D, IMAX, FLTT/FLTE/FLTD, FF) on body rates; output in
                  normalised motor units [-1, 1].
Modelling choices (documented simplifications):
  * torque = rate-PID output × the frame's full-command torque (:mod:`.limits`): ArduPilot's
    normalised roll/pitch/yaw demand times the max differential torque of the frame; clipped to
    ±1 (the motor mixer's range); the PID ``limit`` flag is the previous tick's saturation.
  * the attitude target and error are per-axis Euler angles (ArduPilot uses quaternions and a
    thrust-vector/heading split; identical to first order), yaw error wrapped to ±π.
  * yaw holds the heading: the setpoint is a yaw *rate* (0 in every scenario) as in
    ``input_euler_angle_roll_pitch_euler_rate_yaw``.
  * ATC_RATE_*_MAX (rate limits) are 0 (= off) by default and not modelled.

Position (``ArduPositionController``, 100 Hz; AC_PosControl):
  xy: vel_target = sqrt_controller(pos error, PSC_POSXY_P, WPNAV_ACCEL) (limited to WPNAV_SPEED)
      + ref velocity; accel = PID_2D(vel_target - vel; PSC_VELXY_P/I/D, IMAX as vector length,
      FLTE/FLTD 5 Hz) + ref acceleration, limited to g·tan(lean max); lean angles by the exact
      inverse of the thrust direction for this simulator's frames (pitch tilts thrust to +x,
      roll to -y): pitch = atan(a_fwd/g), roll = atan(-a_left·cos(pitch)/g), lean max ANGLE_MAX.
  z:  vel_target = sqrt_controller(z error, PSC_POSZ_P, WPNAV_ACCEL_Z) + ref velocity, clipped
      to [-WPNAV_SPEED_DN, WPNAV_SPEED_UP]; accel_target = PSC_VELZ_P·(vel error) + ref accel;
      throttle = AC_PID_ACCZ(accel_target, accel) (cm/s² in, ×0.001 → throttle) + hover
      throttle; angle boost 1/clamp(cosφcosθ, 0.5, 1); the motors' 2 Hz throttle low-pass
      (POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ); thrust = throttle × 4·f_max.
      The vertical acceleration is ``Observation.acc[2]`` (the navigation model's bias-corrected
      IMU acceleration, as AC_PosControl reads the AHRS's) when the observation carries one, else
      the backward difference of the observed vertical velocity; the 20 Hz ACCZ error filter
      smooths it.
  Hover throttle: the learned value m_nominal·g/(4·f_max) (MOT_HOVER_LEARN), not the 0.35 default.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from sims.controllers.ac_pid import PIDGains, PIDState, pid_init, pid_step
from sims.controllers.base import AttitudeSetpoint, Observation, Reference
from sims.controllers.discrete import lowpass_alpha, match_dtypes, sqrt_controller
from sims.controllers.limits import GRAVITY_MSS, RECON, authority
from qftjax.errors import QFTInputError

CDEG = math.pi / 18000.0       # centi-degree → rad
# AC_ATTITUDE_ACCEL_{RP,Y}_CONTROLLER_{MIN,MAX}_RADSS (40°/720° roll/pitch, 10°/120° yaw per s²)
_ACC_CTRL_MIN = tuple(math.radians(v) for v in (40.0, 40.0, 10.0))
_ACC_CTRL_MAX = tuple(math.radians(v) for v in (720.0, 720.0, 120.0))

# ArduCopter 4.x library defaults (sims/configs/reconstruction.md, "[arducopter]").
ARDUCOPTER_DEFAULT = {
    "ATC_INPUT_TC": 0.15, "ATC_RATE_FF_ENAB": 1.0,
    "ATC_ANG_RLL_P": 4.5, "ATC_ANG_PIT_P": 4.5, "ATC_ANG_YAW_P": 4.5,
    "ATC_ACCEL_R_MAX": 110000.0, "ATC_ACCEL_P_MAX": 110000.0, "ATC_ACCEL_Y_MAX": 27000.0,
    **{f"ATC_RAT_{ax}_{k}": v for ax in ("RLL", "PIT") for k, v in
       dict(P=0.135, I=0.135, D=0.0036, IMAX=0.5, FLTT=20.0, FLTE=0.0, FLTD=20.0, FF=0.0).items()},
    **{f"ATC_RAT_YAW_{k}": v for k, v in
       dict(P=0.18, I=0.018, D=0.0, IMAX=0.5, FLTT=20.0, FLTE=2.5, FLTD=0.0, FF=0.0).items()},
    "ANGLE_MAX": 3000.0,
    "PSC_POSXY_P": 1.0, "PSC_VELXY_P": 2.0, "PSC_VELXY_I": 1.0, "PSC_VELXY_D": 0.25,
    "PSC_VELXY_IMAX": 1000.0, "PSC_VELXY_FLTE": 5.0, "PSC_VELXY_FLTD": 5.0,
    "PSC_POSZ_P": 1.0, "PSC_VELZ_P": 5.0,
    "PSC_ACCZ_P": 0.5, "PSC_ACCZ_I": 1.0, "PSC_ACCZ_D": 0.0, "PSC_ACCZ_IMAX": 800.0,
    "PSC_ACCZ_FLTT": 0.0, "PSC_ACCZ_FLTE": 20.0, "PSC_ACCZ_FLTD": 0.0,
    "WPNAV_SPEED": 1000.0, "WPNAV_ACCEL": 250.0, "WPNAV_SPEED_UP": 250.0,
    "WPNAV_SPEED_DN": 150.0, "WPNAV_ACCEL_Z": 100.0,
}
# 3DR Iris+ frame-file values (sims/configs/reconstruction.md); everything else as the library
# defaults.
IRIS_PLUS = {**ARDUCOPTER_DEFAULT,
             "ATC_ANG_RLL_P": 11.25, "ATC_ANG_PIT_P": 11.25,
             "ATC_RAT_RLL_P": 0.18225, "ATC_RAT_RLL_I": 0.18225, "ATC_RAT_RLL_D": 0.01125,
             "ATC_RAT_PIT_P": 0.126, "ATC_RAT_PIT_I": 0.126, "ATC_RAT_PIT_D": 0.008325,
             "PSC_VELXY_P": 1.0, "PSC_VELXY_I": 0.5}
PRESETS = {"arducopter_default": ARDUCOPTER_DEFAULT, "iris_plus": IRIS_PLUS}


def make_params(preset: str = "arducopter_default", overrides: dict | None = None) -> dict:
    """Params pytree (dict of float leaves) from a preset and overrides (ArduPilot names)."""
    if preset not in PRESETS:
        raise QFTInputError("arducopter.preset", preset, f"one of {sorted(PRESETS)}")
    out = dict(PRESETS[preset])
    for k, v in (overrides or {}).items():
        if k not in out:
            raise QFTInputError(f"arducopter.overrides.{k}", v, "a known ArduPilot parameter "
                                f"name ({len(out)} supported, e.g. ATC_RAT_PIT_P)")
        try:
            fv = float(v)
        except (TypeError, ValueError):
            raise QFTInputError(f"arducopter.overrides.{k}", v, "a number") from None
        if not math.isfinite(fv):
            raise QFTInputError(f"arducopter.overrides.{k}", v, "a finite number")
        out[k] = fv
    return {k: jnp.asarray(v, dtype=float) for k, v in out.items()}


def parse_param_text(text: str, source: str = "param file") -> tuple[dict, list[str]]:
    """Parse an ArduPilot ``.param`` file's text (``NAME,VALUE`` or ``NAME VALUE``, ``#`` comments).

    Returns (known values, sorted unknown names). Malformed lines or non-numeric values raise
    QFTInputError naming the line.
    """
    known, unknown = {}, set()
    for i, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [p for p in line.replace(",", " ").replace("\t", " ").split(" ") if p]
        if len(parts) != 2:
            raise QFTInputError(f"{source}:{i}", raw, "a line 'NAME,VALUE' or 'NAME VALUE'")
        name, sval = parts
        try:
            val = float(sval)
        except ValueError:
            raise QFTInputError(f"{source}:{i}.{name}", sval, "a number") from None
        if not math.isfinite(val):
            raise QFTInputError(f"{source}:{i}.{name}", sval, "a finite number")
        if name in ARDUCOPTER_DEFAULT:
            known[name] = val
        else:
            unknown.add(name)
    return known, sorted(unknown)


def _pid(P, ax, scale=1.0, imax_scale=1.0):
    g = lambda k: P[f"{ax}_{k}"]  # noqa: E731
    return PIDGains(g("P") * scale, g("I") * scale, g("D") * scale, g("IMAX") * imax_scale,
                    g("FLTT"), g("FLTE"), g("FLTD"), g("FF") * scale)


def _wrap_pi(a):
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ArduAttitudeState:
    """State of :class:`ArduAttitudeController` (axes roll, pitch, yaw)."""

    att_target: jax.Array   # (3,) shaped attitude target, rad
    rate_ff: jax.Array      # (3,) shaped Euler-rate feed-forward, rad/s
    started: jax.Array      # () bool: False until the first tick (target snaps to the attitude)
    pids: tuple             # three PIDState: rate PIDs roll, pitch, yaw
    sat: jax.Array          # (3,) bool: rate-PID output saturated on the last tick


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ArduPositionState:
    """State of :class:`ArduPositionController`."""

    err: jax.Array          # (2,) filtered horizontal velocity error, m/s
    deriv: jax.Array        # (2,) filtered derivative of err, m/s²
    integ: jax.Array        # (2,) velocity integrator, m/s²
    started: jax.Array      # () bool: False until the first tick (filter reset)
    limited: jax.Array      # () bool: lean limit active on the last tick
    vz_prev: jax.Array      # () previous observed vertical velocity, m/s
    accz: PIDState          # vertical-acceleration PID
    thr_limit: jax.Array    # () bool: throttle at a limit on the last tick
    thr_f: jax.Array        # () low-passed throttle (motors' 2 Hz filter)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ArduAttitudeController:
    """ArduCopter attitude + rate controller. params: ArduPilot-named dict; torque_max_nm (3,)."""

    params: dict
    torque_max_nm: jax.Array

    @staticmethod
    def make(params: dict | None = None, vehicle: dict | None = None) -> "ArduAttitudeController":
        auth = authority(**{**RECON, **(vehicle or {})})
        return ArduAttitudeController(params if params is not None else make_params(),
                                      jnp.asarray(auth["torque_max_nm"], dtype=float))

    def init(self) -> ArduAttitudeState:
        z = jnp.zeros(3)
        return ArduAttitudeState(att_target=z, rate_ff=z, started=jnp.zeros((), bool),
                                 pids=tuple(pid_init() for _ in range(3)), sat=jnp.zeros(3, bool))

    def step(self, state: ArduAttitudeState, obs: Observation, sp: AttitudeSetpoint, dt: float):
        P = self.params
        dtype = jnp.result_type(obs.euler)
        att = obs.euler
        started = state.started
        tgt = jnp.where(started, state.att_target, att)
        rate_ff = jnp.where(started, state.rate_ff, jnp.zeros_like(state.rate_ff))
        acc = jnp.stack([P["ATC_ACCEL_R_MAX"], P["ATC_ACCEL_P_MAX"], P["ATC_ACCEL_Y_MAX"]]) * CDEG
        tc = jnp.maximum(P["ATC_INPUT_TC"], 0.01)
        ff_on = P["ATC_RATE_FF_ENAB"] > 0.5
        # input shaping (roll, pitch: angle; yaw: rate)
        sp_rp = jnp.stack([sp.roll, sp.pitch])
        want = sqrt_controller(_wrap_pi(sp_rp - tgt[:2]), 1.0 / tc, acc[:2], dt)
        want = jnp.concatenate([want, jnp.asarray(sp.yaw_rate)[None]])
        shaped = jnp.where(acc > 0, jnp.clip(want, rate_ff - acc * dt, rate_ff + acc * dt), want)
        new_ff = jnp.where(ff_on, shaped, 0.0)
        # angle loop (on the target before this tick's update, as attitude_controller_run_quat):
        # sqrt controller on the attitude error, plus the shaped rate feed-forward
        angp = jnp.stack([P["ATC_ANG_RLL_P"], P["ATC_ANG_PIT_P"], P["ATC_ANG_YAW_P"]])
        lim = jnp.clip(acc / 2, jnp.asarray(_ACC_CTRL_MIN, acc.dtype),
                       jnp.asarray(_ACC_CTRL_MAX, acc.dtype))
        lim = jnp.where(acc > 0, lim, 0.0)
        err = _wrap_pi(tgt - att)
        rate_target = sqrt_controller(err, angp, lim, dt) + _euler_rates_to_body(tgt, new_ff)
        # target update: integrate the shaped rate (FF disabled: roll/pitch target = setpoint)
        snap_rp = jnp.concatenate([sp_rp, tgt[2:] + jnp.asarray(sp.yaw_rate)[None] * dt])
        tgt = jnp.where(ff_on, tgt + new_ff * dt, snap_rp)
        tgt = tgt.at[2].set(_wrap_pi(tgt[2]))
        # rate loop
        outs, pids = [], []
        for i, ax in enumerate(("ATC_RAT_RLL", "ATC_RAT_PIT", "ATC_RAT_YAW")):
            o, s = pid_step(_pid(P, ax), state.pids[i], rate_target[i], obs.rates[i], dt,
                            limit=state.sat[i])
            outs.append(o)
            pids.append(s)
        out = jnp.stack(outs)
        torques = jnp.clip(out, -1.0, 1.0) * self.torque_max_nm
        new = ArduAttitudeState(att_target=tgt, rate_ff=new_ff, started=jnp.ones((), bool), pids=tuple(pids),
                   sat=jnp.abs(out) >= 1.0)
        return torques.astype(dtype), match_dtypes(new, state)


def _euler_rates_to_body(eu, de):
    phi, th = eu[0], eu[1]
    p = de[0] - jnp.sin(th) * de[2]
    q = jnp.cos(phi) * de[1] + jnp.sin(phi) * jnp.cos(th) * de[2]
    r = -jnp.sin(phi) * de[1] + jnp.cos(phi) * jnp.cos(th) * de[2]
    return jnp.stack([p, q, r])


def _sqrt_controller_vec(err, p, lim, dt):
    """AC_P_2D-style sqrt controller on the error vector's length."""
    n = jnp.sqrt(jnp.sum(err ** 2) + 1e-30)
    return err / n * sqrt_controller(n, p, lim, dt)


def accel_to_lean(a_world_xy, yaw, lean_max_rad):
    """Lean angles (roll, pitch) rad producing horizontal acceleration ``a`` (m/s²) at heading yaw.

    Exact for thrust along body z with ZYX Euler in this simulator's z-up frames: in the heading
    frame a_fwd = g·tanθ, a_left = -g·tanφ/cosθ. The acceleration is first limited to g·tan(lean).
    """
    amax = GRAVITY_MSS * jnp.tan(lean_max_rad)
    n = jnp.sqrt(jnp.sum(a_world_xy ** 2) + 1e-30)
    a = a_world_xy * jnp.minimum(1.0, amax / n)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    a_fwd = c * a[0] + s * a[1]
    a_left = -s * a[0] + c * a[1]
    pitch = jnp.arctan(a_fwd / GRAVITY_MSS)
    roll = jnp.arctan(-a_left * jnp.cos(pitch) / GRAVITY_MSS)
    return roll, pitch, n > amax


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ArduPositionController:
    """ArduCopter AC_PosControl (xy and z). thr_hover, thrust_max_n from the vehicle (see module)."""

    params: dict
    thr_hover: jax.Array
    thrust_max_n: jax.Array
    throttle_cutoff_hz: jax.Array    # POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ (2 Hz, a firmware constant)

    @staticmethod
    def make(params: dict | None = None, vehicle: dict | None = None) -> "ArduPositionController":
        auth = authority(**{**RECON, **(vehicle or {})})
        return ArduPositionController(params if params is not None else make_params(),
                                      jnp.asarray(auth["thr_hover"], dtype=float),
                                      jnp.asarray(auth["thrust_max_n"], dtype=float),
                                      jnp.asarray(2.0))

    def init(self) -> ArduPositionState:
        z2 = jnp.zeros(2)
        return ArduPositionState(err=z2, deriv=z2, integ=z2, started=jnp.zeros((), bool),
                                 limited=jnp.zeros((), bool), vz_prev=jnp.zeros(()), accz=pid_init(),
                                 thr_limit=jnp.zeros((), bool), thr_f=jnp.zeros(()))

    def step(self, state: ArduPositionState, obs: Observation, ref: Reference, dt: float):
        P = self.params
        pos, vel = obs.pos, obs.vel
        rpos, rvel, racc = ref.pos, ref.vel, ref.acc
        started = state.started
        # --- horizontal: P (sqrt) -> velocity PID_2D -> acceleration -> lean angles
        vcorr = _sqrt_controller_vec(rpos[:2] - pos[:2], P["PSC_POSXY_P"],
                                     P["WPNAV_ACCEL"] / 100.0, dt)
        vmax = P["WPNAV_SPEED"] / 100.0
        vn = jnp.sqrt(jnp.sum(vcorr ** 2) + 1e-30)
        vcorr = vcorr * jnp.minimum(1.0, vmax / vn)
        verr_raw = vcorr + rvel[:2] - vel[:2]
        a_e = lowpass_alpha(dt, P["PSC_VELXY_FLTE"])
        a_d = lowpass_alpha(dt, P["PSC_VELXY_FLTD"])
        err = jnp.where(started, state.err + a_e * (verr_raw - state.err), verr_raw)
        deriv = jnp.where(started, state.deriv + a_d * ((err - state.err) / dt - state.deriv),
                          jnp.zeros_like(state.deriv))
        delta = err * P["PSC_VELXY_I"] * dt
        integ_prev = state.integ
        # integrator held when the lean limit is active and the step would grow the integrator
        grow = jnp.sum(delta * integ_prev) > 0
        integ = jnp.where(state.limited & grow, integ_prev, integ_prev + delta)
        imax = P["PSC_VELXY_IMAX"] / 100.0
        inorm = jnp.sqrt(jnp.sum(integ ** 2) + 1e-30)
        integ = integ * jnp.minimum(1.0, imax / inorm)
        acc_xy = P["PSC_VELXY_P"] * err + integ + P["PSC_VELXY_D"] * deriv + racc[:2]
        roll, pitch, limited = accel_to_lean(acc_xy, obs.euler[2],
                                             P["ANGLE_MAX"] * CDEG)
        # --- vertical: P (sqrt) -> velocity P -> acceleration PID -> throttle
        vz_t = sqrt_controller(rpos[2] - pos[2], P["PSC_POSZ_P"], P["WPNAV_ACCEL_Z"] / 100.0, dt)
        vz_t = jnp.clip(vz_t + rvel[2], -P["WPNAV_SPEED_DN"] / 100.0, P["WPNAV_SPEED_UP"] / 100.0)
        az_t = P["PSC_VELZ_P"] * (vz_t - vel[2]) + racc[2]
        if obs.acc is None:        # no accelerometer in the observation: differentiate velocity
            az_meas = jnp.where(started, (vel[2] - state.vz_prev) / dt, 0.0)
        else:                      # AC_PosControl: the AHRS (EKF) vertical acceleration
            az_meas = obs.acc[2]
        # AC_PID_ACCZ works in cm/s² with output ×0.001: in m/s² the gains scale by 0.1
        g = PIDGains(P["PSC_ACCZ_P"] * 0.1, P["PSC_ACCZ_I"] * 0.1, P["PSC_ACCZ_D"] * 0.1,
                     P["PSC_ACCZ_IMAX"] * 0.001, P["PSC_ACCZ_FLTT"], P["PSC_ACCZ_FLTE"],
                     P["PSC_ACCZ_FLTD"], jnp.zeros_like(P["PSC_ACCZ_P"]))
        thr_pid, accz = pid_step(g, state.accz, az_t, az_meas, dt, limit=state.thr_limit)
        thr = thr_pid + self.thr_hover
        cos_tilt = jnp.cos(obs.euler[0]) * jnp.cos(obs.euler[1])
        boost = 1.0 / jnp.clip(cos_tilt, 0.5, 1.0) * jnp.clip(10.0 * cos_tilt, 0.0, 1.0)
        thr_b = thr * boost
        a_thr = lowpass_alpha(dt, self.throttle_cutoff_hz)     # motors' throttle filter
        thr_f = jnp.where(started, state.thr_f + a_thr * (thr_b - state.thr_f), thr_b)
        thr_out = jnp.clip(thr_f, 0.0, 1.0)
        dtype = jnp.result_type(obs.pos)
        sp = AttitudeSetpoint(roll=roll.astype(dtype), pitch=pitch.astype(dtype),
                              yaw_rate=jnp.zeros((), dtype),
                              thrust=(thr_out * self.thrust_max_n).astype(dtype))
        new = ArduPositionState(err=err, deriv=deriv, integ=integ, started=jnp.ones((), bool),
                                limited=limited, vz_prev=vel[2], accz=accz,
                                thr_limit=(thr_f >= 1.0) | (thr_f <= 0.0), thr_f=thr_f)
        return sp, match_dtypes(new, state)


_POSITIVE_PARAMS = ("ANGLE_MAX", "WPNAV_SPEED", "WPNAV_ACCEL", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN",
                    "WPNAV_ACCEL_Z")


def param_value(name: str, v, field: str) -> float:
    """An ArduCopter parameter value: finite, >= 0 (gains, limits, filter cut-offs), > 0 for the
    navigation speeds/accelerations and ANGLE_MAX (<= 8000 cdeg), ATC_RATE_FF_ENAB 0 or 1."""
    from qftjax.config.schema import number
    if name in _POSITIVE_PARAMS:
        x = number(v, field, lo=0.0, lo_open=True, hi=8000.0 if name == "ANGLE_MAX" else None)
    else:
        x = number(v, field, lo=0.0)
    if name == "ATC_RATE_FF_ENAB" and x not in (0.0, 1.0):
        raise QFTInputError(field, v, "0 or 1")
    return x


@dataclass(frozen=True)
class ArduCopterConfig:
    """``[arducopter]``: ``preset`` (arducopter_default | iris_plus), ``param_file`` (an ArduPilot
    .param file, read by the study loader: ``param_values`` / ``param_file_unknown``) applied over
    the preset, then ``overrides`` (ArduPilot names → values)."""

    preset: str = "arducopter_default"
    overrides: tuple = ()            # ((NAME, value), ...)
    param_file: str | None = None
    param_values: tuple = ()         # ((NAME, value), ...) read from param_file
    param_file_unknown: tuple = ()   # names in param_file this model does not use

    @classmethod
    def from_dict(cls, d: dict | None, param_values: dict | None = None,
                  param_file_unknown=()) -> "ArduCopterConfig":
        from qftjax.config.schema import check_keys, choice, number, table
        d = check_keys({} if d is None else d, ("preset", "overrides", "param_file"), "arducopter")
        preset = choice(d.get("preset", "arducopter_default"), "arducopter.preset", sorted(PRESETS))
        ov = table(d.get("overrides", {}), "arducopter.overrides")
        check_keys(ov, ARDUCOPTER_DEFAULT, "arducopter.overrides")
        overrides = tuple((k, param_value(k, v, f"arducopter.overrides.{k}")) for k, v in ov.items())
        pf = d.get("param_file")
        if pf is not None and not isinstance(pf, str):
            raise QFTInputError("arducopter.param_file", pf, "a path to an ArduPilot .param file")
        for k, v in (param_values or {}).items():
            param_value(k, v, f"arducopter.param_file ({pf}): {k}")
        return cls(preset, overrides, pf, tuple((param_values or {}).items()), tuple(param_file_unknown))

    def params(self) -> dict:
        return make_params(self.preset, {**dict(self.param_values), **dict(self.overrides)})


def from_config(cfg: "ArduCopterConfig | None" = None, vehicle: dict | None = None):
    """(position, attitude) controllers of a typed ``[arducopter]`` section."""
    params = (cfg or ArduCopterConfig()).params()
    return ArduPositionController.make(params, vehicle), ArduAttitudeController.make(params, vehicle)
