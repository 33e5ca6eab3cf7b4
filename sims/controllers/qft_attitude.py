"""QFT roll/pitch attitude controller (2-DOF: prefilter + feedback) with a PID yaw-rate loop.

Roll and pitch share one design (the paper's): controller IC(s) and prefilter IPF(s), given as
continuous coefficients in descending powers. IC must have the paper's structure "integrator plus
up to two zeros", ``IC(s) = (a2·s² + a1·s + a0)/(c·s)``, i.e. the PID form

    IC(s) = Kp + Ki/s + Kd·s,   Kp = a1/c, Ki = a0/c, Kd = a2/c

(default [RECON] hand design of sims/configs/reconstruction.md: 0.38·(s+1)²/s → Kp 0.76,
Ki 0.38, Kd 0.38). The pure derivative makes IC improper, which is why the paper low-passes the
angle error at 20 Hz, F(s) = ω_f/(s+ω_f), before differentiating. Realised continuous controller
(``realised_tf``):

* ``filter_mode="error"`` (the whole error is filtered, as the paper words it)
  C(s) = IC(s)·F(s) = (Kd·s² + Kp·s + Ki)·ω_f / (s·(s + ω_f))
* ``filter_mode="derivative"`` (default, the loop the QFT verifier checks: only the derivative
  term is filtered)
  C(s) = Kp + Ki/s + Kd·s·ω_f/(s + ω_f)

Discretisation: each parallel branch is mapped by Tustin s = c(z-1)/(z+1), c = 2/T (or prewarped,
c = ω_p/tan(ω_pT/2); :func:`qftjax.linear.kernels.tustin_constant`, the verifier's map); the map
is a ring homomorphism, so the sum of the mapped branches *is* the Tustin image of C(s)
(``discrete_tf`` returns it as one biquad). The branches are first-order recurrences (a = ω_f/c):

    filtered error   e_f[k] = ((1-a)·e_f[k-1] + a·(e[k] + e[k-1]))/(1+a)     Tustin(F)
    filtered deriv.  d[k]   = (ω_f·(e[k]-e[k-1]) + (1-a)·d[k-1])/(1+a)       Tustin(s·F)
    integrator       I[k]   = I[k-1] + (Ki/c)·(x[k] + x[k-1])                 Tustin(Ki/s)

(the (z+1) factor of the Tustin differentiator cancels against Tustin(F), so the derivative branch
has no pole at z = -1). This parallel form of first-order sections is numerically robust at 400 Hz
and lets the integrator be clamped on its own.

Anti-windup: conditional integration (the integrator holds while the output is saturated and the
increment would push it further) plus a clamp ``|I| ≤ integrator_max_nm``; outputs clipped to
``torque_max_nm``. The prefilter IPF (order ≤ 2, Tustin, direct form II transposed) shapes the
roll/pitch setpoint; it starts at steady state on the first tick, so a non-zero initial setpoint
gives no step. The error uses ``obs.euler`` (the controller owns its 20 Hz filter; the sensor's
``euler_filt`` is not used, to avoid filtering twice). ``obs.euler`` is the attitude estimate,
which ArduPilot's EKF3 integrates from the IMU's delta angles: those accumulate the *raw* gyro
samples (AP_InertialSensor_Backend::_notify_new_gyro_raw_sample; NavEKF3_core::readIMUData reads
get_delta_angle), not the INS_GYRO_FILTER output, so the IMU's 20 Hz two-pole filter is not in
this roll/pitch loop and the verifier's ``[loop]`` (without it) is the flown loop. The yaw-rate PID
below reads ``obs.rates``, the filtered gyro, as ArduCopter's rate loops do.

Yaw: ArduCopter-like AC_PID on the body yaw rate r with setpoint ``sp.yaw_rate`` (0 in the paper):
P 0.18, I 0.018, D 0, IMAX 0.5, error filter 2.5 Hz, target filter 20 Hz; its normalised output
times the frame's full-yaw torque (see :mod:`sims.controllers.limits`) is the yaw torque.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import QFTInputError
from qftjax.linear.kernels import tustin, tustin_constant
from sims.controllers.ac_pid import PIDGains, PIDState, pid_init, pid_step
from sims.controllers.attitude_config import AttitudeConfig  # the [attitude] section (no JAX)
from sims.controllers.base import AttitudeSetpoint, Observation
from sims.controllers.discrete import match_dtypes
from sims.controllers.limits import max_torques_nm

_TAU_MAX = max_torques_nm()                 # [RECON] vehicle, ArduPilot-style authority

DEFAULT_IC = ((0.38, 0.76, 0.38), (1.0, 0.0))   # [RECON] 0.38·(s+1)²/s, N·m/rad
DEFAULT_IPF = ((3.0,), (1.0, 3.0))              # [RECON] 3/(s+3)
FILTER_MODES = ("error", "derivative")


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class QFTAttitudeState:
    """State of :class:`QFTAttitudeController` (roll, pitch along the (2,) axes)."""

    pf: jax.Array           # (2, n) prefilter DF2T states
    e_prev: jax.Array       # (2,) previous angle error, rad
    ef_prev: jax.Array      # (2,) previous filtered error, rad
    d: jax.Array            # (2,) filtered derivative of the error, rad/s
    integ: jax.Array        # (2,) integrator outputs, N·m
    sat: jax.Array          # (2,) bool: output saturated on the last tick
    started: jax.Array      # () bool: False until the first tick (steady-state prefilter start)
    yaw: PIDState           # yaw-rate AC_PID state
    yaw_sat: jax.Array      # () bool: yaw torque saturated on the last tick


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class QFTAttitudeController:
    """QFT roll/pitch + PID yaw-rate controller. Every number is a pytree leaf.

    kp, ki, kd:        PID form of IC (N·m/rad, N·m/(rad·s), N·m·s/rad)
    pf_num, pf_den:    prefilter IPF(s), descending powers, order ≤ 2
    filter_hz:         error low-pass before derivative action (Hz)
    prewarp_rad_s:     Tustin prewarp frequency (rad/s, 0 < ω_p < Nyquist; None = plain Tustin)
    torque_max_nm:     (3,) output limits roll, pitch, yaw
    integrator_max_nm: clamp of the roll/pitch integrators
    yaw:               AC_PID gains of the yaw-rate loop (normalised units)
    yaw_torque_nm:     torque at a normalised yaw command of 1
    filter_mode:       static, "error" or "derivative"
    """

    kp: jax.Array
    ki: jax.Array
    kd: jax.Array
    pf_num: jax.Array
    pf_den: jax.Array
    filter_hz: jax.Array
    prewarp_rad_s: jax.Array | None
    torque_max_nm: jax.Array
    integrator_max_nm: jax.Array
    yaw: PIDGains
    yaw_torque_nm: jax.Array
    filter_mode: str = field(default="derivative", metadata=dict(static=True))

    # ---------------------------------------------------------------- construction
    @staticmethod
    def from_design(controller=DEFAULT_IC, prefilter=DEFAULT_IPF, *, filter_hz=20.0,
                    filter_mode="derivative", prewarp_rad_s=None, torque_max_nm=_TAU_MAX,
                    integrator_max_nm=None, yaw=None, yaw_torque_nm=None
                    ) -> "QFTAttitudeController":
        """Build from continuous (num, den) pairs; raises QFTInputError on a wrong structure."""
        kp, ki, kd = pid_form(*controller)
        pf_num, pf_den = _check_prefilter(*prefilter)
        if filter_mode not in FILTER_MODES:
            raise QFTInputError("attitude.filter_mode", filter_mode, f"one of {FILTER_MODES}")
        _positive("attitude.filter_hz", filter_hz)
        if prewarp_rad_s is not None and not (np.isfinite(prewarp_rad_s) and prewarp_rad_s > 0):
            raise QFTInputError("attitude.prewarp_rad_s", prewarp_rad_s,
                                "a frequency > 0 rad/s below Nyquist, or None (plain Tustin)")
        tau = np.asarray(torque_max_nm, dtype=float)
        if tau.shape != (3,) or not np.all(tau > 0):
            raise QFTInputError("attitude.torque_max_nm", torque_max_nm, "three positive numbers")
        imax = 0.5 * float(min(tau[0], tau[1])) if integrator_max_nm is None else integrator_max_nm
        _positive("attitude.integrator_max_nm", imax)
        yaw = AttitudeConfig().yaw_gains() if yaw is None else yaw     # the [attitude] defaults
        ytq = tau[2] if yaw_torque_nm is None else yaw_torque_nm
        f = lambda v: jnp.asarray(v, dtype=float)
        return QFTAttitudeController(f(kp), f(ki), f(kd), f(pf_num), f(pf_den), f(filter_hz),
                                     None if prewarp_rad_s is None else f(prewarp_rad_s), f(tau), f(imax), yaw,
                                     f(ytq), filter_mode)

    # ---------------------------------------------------------------- interface
    def init(self) -> QFTAttitudeState:
        z2 = jnp.zeros(2)
        n_pf = self.pf_den.shape[0] - 1
        return QFTAttitudeState(pf=jnp.zeros((2, n_pf)), e_prev=z2, ef_prev=z2, d=z2, integ=z2,
                                sat=jnp.zeros(2, dtype=bool), started=jnp.zeros((), dtype=bool),
                                yaw=pid_init(), yaw_sat=jnp.zeros((), dtype=bool))

    def step(self, state: QFTAttitudeState, obs: Observation, sp: AttitudeSetpoint, dt: float):
        """One control tick: torques (3,) N·m and the new state."""
        dtype = jnp.result_type(obs.euler)
        c = tustin_constant(dt, self.prewarp_rad_s, "attitude.prewarp_rad_s", jnp)
        wf = 2.0 * jnp.pi * self.filter_hz
        a = wf / c
        ref_in = jnp.stack([sp.roll, sp.pitch])
        bz, az = tustin(self.pf_num, self.pf_den, dt, self.prewarp_rad_s, "attitude.prewarp_rad_s", jnp)
        pf = jnp.where(state.started, state.pf, _df2t_steady(bz, az, ref_in))
        r, pf = _df2t_step(bz, az, pf, ref_in)
        e = r - obs.euler[:2]
        e_prev = jnp.where(state.started, state.e_prev, e)
        ef_prev = jnp.where(state.started, state.ef_prev, e)
        e_f = ((1 - a) * ef_prev + a * (e + e_prev)) / (1 + a)
        d = ((wf * (e - e_prev) + (1 - a) * state.d) / (1 + a))
        x, x_prev = (e_f, ef_prev) if self.filter_mode == "error" else (e, e_prev)
        di = self.ki / c * (x + x_prev)
        u_lin = self.kp * x + self.kd * d
        tau = self.torque_max_nm[:2]
        u_try = u_lin + state.integ + di
        hold = (jnp.abs(u_try) > tau) & (jnp.sign(di) == jnp.sign(u_try))
        integ = jnp.clip(jnp.where(hold, state.integ, state.integ + di),
                         -self.integrator_max_nm, self.integrator_max_nm)
        u_rp_raw = u_lin + integ
        u_rp = jnp.clip(u_rp_raw, -tau, tau)
        y_out, ystate = pid_step(self.yaw, state.yaw, sp.yaw_rate, obs.rates[2], dt,
                                 limit=state.yaw_sat)
        u_y_raw = y_out * self.yaw_torque_nm
        u_y = jnp.clip(u_y_raw, -self.torque_max_nm[2], self.torque_max_nm[2])
        torques = jnp.concatenate([u_rp, u_y[None]]).astype(dtype)
        new = QFTAttitudeState(pf=pf, e_prev=e, ef_prev=e_f, d=d, integ=integ,
                               sat=jnp.abs(u_rp_raw) >= tau, started=jnp.ones((), dtype=bool),
                               yaw=ystate, yaw_sat=jnp.abs(u_y_raw) >= self.torque_max_nm[2])
        return torques, match_dtypes(new, state)

    # ---------------------------------------------------------------- analysis
    def realised_tf(self):
        """Continuous (num, den) of the realised roll/pitch controller (with the filter), numpy."""
        kp, ki, kd = float(self.kp), float(self.ki), float(self.kd)
        wf = 2 * np.pi * float(self.filter_hz)
        if self.filter_mode == "error":
            return np.array([kd * wf, kp * wf, ki * wf]), np.array([1.0, wf, 0.0])
        # Kp + Ki/s + Kd s wf/(s+wf) over s(s+wf)
        num = np.polyadd(np.polyadd(kp * np.array([1.0, wf, 0.0]), ki * np.array([1.0, wf])),
                         kd * wf * np.array([1.0, 0.0, 0.0]))
        return num, np.array([1.0, wf, 0.0])

    def discrete_tf(self, dt: float):
        """Discrete (num_z, den_z) of the realised controller, assembled from the branch maps."""
        c = float(tustin_constant(dt, self.prewarp_rad_s, "attitude.prewarp_rad_s", jnp))
        wf = 2 * np.pi * float(self.filter_hz)
        a = wf / c
        kp, ki, kd = float(self.kp), float(self.ki), float(self.kd)
        den_f = np.array([1 + a, -(1 - a)])               # (1+a) z - (1-a)
        f_num = a * np.array([1.0, 1.0])                   # Tustin(F) = a(z+1)/den_f
        d_num = wf * np.array([1.0, -1.0])                 # Tustin(sF) = wf(z-1)/den_f
        i_num, i_den = np.array([1.0, 1.0]) / c, np.array([1.0, -1.0])   # Tustin(1/s)
        den = np.polymul(den_f, i_den)
        if self.filter_mode == "error":
            p_part = kp * np.polymul(f_num, i_den)
            i_part = ki * np.polymul(f_num, i_num)
        else:
            p_part = kp * den
            i_part = ki * np.polymul(i_num, den_f)
        num = np.polyadd(np.polyadd(p_part, i_part), kd * np.polymul(d_num, i_den))
        return num / den[0], den / den[0]

    def prefilter_discrete(self, dt: float):
        bz, az = tustin(self.pf_num, self.pf_den, dt, self.prewarp_rad_s, "attitude.prewarp_rad_s", jnp)
        return np.asarray(bz), np.asarray(az)

    # ---------------------------------------------------------------- config
    @staticmethod
    def from_config(attitude: "AttitudeConfig | None" = None, loop=None, controller=None,
                    prefilter=None) -> "QFTAttitudeController":
        """Build from the typed ``[attitude]`` section, the flown loop (``qftjax.loop.SampledLoop``:
        derivative filter, filter mode, prewarp; None = its defaults) and the design's controller
        and prefilter (``TransferFunction`` or (num, den); None = the [RECON] hand design)."""
        from qftjax.loop import SampledLoop
        att = AttitudeConfig() if attitude is None else attitude
        loop = SampledLoop() if loop is None else loop
        if loop.derivative_filter_hz is None:
            raise QFTInputError("loop.derivative_filter_hz", None, "the flown QFT attitude controller "
                                "realises its derivative through a low-pass: give a cutoff in Hz")
        yaw = att.yaw_gains()
        return QFTAttitudeController.from_design(
            _num_den(controller, DEFAULT_IC), _num_den(prefilter, DEFAULT_IPF),
            filter_hz=float(loop.derivative_filter_hz), filter_mode=loop.filter_mode,
            prewarp_rad_s=loop.prewarp_rad_s,
            torque_max_nm=_TAU_MAX if att.torque_max_nm is None else att.torque_max_nm,
            integrator_max_nm=att.integrator_max_nm, yaw=yaw, yaw_torque_nm=att.yaw_torque_nm)


# -------------------------------------------------------------------- helpers
def pid_form(num, den):
    """(Kp, Ki, Kd) of IC(s) = (a2 s² + a1 s + a0)/(c s); QFTInputError for other structures."""
    num = np.atleast_1d(np.asarray(num, dtype=float))
    den = np.atleast_1d(np.asarray(den, dtype=float))
    if not (np.all(np.isfinite(num)) and np.all(np.isfinite(den))):
        raise QFTInputError("design.controller", (num.tolist(), den.tolist()), "finite numbers")
    if den.shape != (2,) or den[1] != 0.0 or den[0] == 0.0 or num.shape[0] > 3:
        raise QFTInputError("design.controller", (num.tolist(), den.tolist()),
                            "integrator plus up to two zeros: num=[a2,a1,a0], den=[c,0]")
    a = np.concatenate([np.zeros(3 - num.shape[0]), num]) / den[0]
    return a[1], a[2], a[0]


def _check_prefilter(num, den):
    num = np.atleast_1d(np.asarray(num, dtype=float))
    den = np.atleast_1d(np.asarray(den, dtype=float))
    ok = (np.all(np.isfinite(num)) and np.all(np.isfinite(den)) and 2 <= den.shape[0] <= 3
          and num.shape[0] <= den.shape[0] and den[0] != 0
          and np.all(np.real(np.roots(den)) < 0))
    if not ok:
        raise QFTInputError("design.prefilter", (num.tolist(), den.tolist()),
                            "a stable proper transfer function of order 1 or 2")
    num = np.concatenate([np.zeros(den.shape[0] - num.shape[0]), num])
    return num, den


def _positive(name, v):
    if not (np.isfinite(v) and v > 0):
        raise QFTInputError(name, v, "a positive number")


def _df2t_step(b, a, s, x):
    """Direct form II transposed, vectorised over the leading axis of s (shape (m, n))."""
    y = b[0] * x + (s[:, 0] if s.shape[1] else 0.0)
    cols = []
    n = s.shape[1]
    for i in range(n):
        nxt = s[:, i + 1] if i + 1 < n else 0.0
        cols.append(nxt + b[i + 1] * x - a[i + 1] * y)
    return y, (jnp.stack(cols, axis=1) if n else s)


def _df2t_steady(b, a, x):
    """DF2T state that outputs G(1)·x for a constant input x."""
    g = jnp.sum(b) / jnp.sum(a)
    y = g * x
    n = b.shape[0] - 1
    cols = [None] * n
    nxt = 0.0
    for i in reversed(range(n)):
        nxt = nxt + b[i + 1] * x - a[i + 1] * y
        cols[i] = nxt
    return jnp.stack(cols, axis=1) if n else jnp.zeros((x.shape[0], 0))


def _num_den(tf, default):
    if tf is None:
        return default
    if isinstance(tf, tuple):
        return tf
    return (np.asarray(tf.num, dtype=float), np.asarray(tf.den, dtype=float))
