"""Hand-vectorised NumPy reference of the *flown* closed loop (benchmark baseline of sim_throughput).

The same model as :func:`sims.rollout.rollout` flies in ``sims/configs/paper.toml``'s scenarios,
written on (B,)-arrays (vectors as (3, B), batch last) instead of ``vmap``:

* vehicle: sims.vehicle.dynamics (rigid body, rotor lag, linear + quadratic drag, rotor
  gyroscopic terms when ``rotor_inertia`` > 0, "+" or "x" frame), the mixer with clipping, RK4
  substeps with the rotor commands and the environment held over the tick, quaternion
  normalisation; free flight or the gimbal (translation locked, viscous friction);
* environment: mean wind (power-law shear), the exact discrete Dryden filters of the
  ``WindCases``, 1-cosine gust and user series, the external force/torque window and the paper's
  hanging mass (sims.environment.disturbances), all evaluated at the tick's start as the JAX side;
* sensors: Euler / rate noise at every attitude tick, the 20 Hz first-order Euler filter, the
  IMU's two-pole gyro filter (INS_GYRO_FILTER) and, for a position controller that reads an
  accelerometer (ArduCopter), the accelerometer model and its two-pole filter;
* navigation (sims.navigation, when enabled): GPS with Gauss-Markov bias, baro, IMU and the
  per-axis Kalman filter at the position rate; an every-tick position controller between
  estimator updates reads the estimate propagated by the bias-corrected IMU acceleration;
* controllers: the QFT roll/pitch controller with its prefilter and AC_PID yaw loop
  (sims.controllers.qft_attitude), the Mamdani fuzzy position controllers with exact centroid
  defuzzification and the optional integral / acceleration-feedforward paths
  (sims.controllers.fuzzy_position, qftjax.fuzzy), and ArduCopter's AC_AttitudeControl +
  AC_PosControl with the S-curve path clock (sims.controllers.arducopter, ac_pid, discrete);
* the multi-rate schedule, the failure checks (state frozen at the first failure), the metric
  sums and the final status of sims.rollout.

Hand-vectorisation choices (exact, not approximations): constants of the shared controller
parameters (limits, filter coefficients, Tustin coefficients) are computed once; exact-zero
model terms (zero gust / series / shear / disturbance, ideal rotors) are skipped; the navigation
covariance and Kalman gains, which depend on no sample (shared noise model, tick-based
measurement schedule), are propagated once for the batch; controller states of a sample that has
failed keep being computed (only its plant state, sensor filter, status and metrics freeze, as
nothing else of a failed sample is visible in the outputs).

Noise: ``noise="generator"`` (the benchmark) draws the same distributions from a NumPy
``Generator``; ``noise="threefry"`` replicates sims.rng's counter-based Threefry-2x32 draws
(same key words, counters and streams; erf^-1 from scipy), so a run can be compared with the JAX
rollout draw for draw (tests/test_bench_numpy_flown.py).

Not supported (raises): fuzzy defuzzification other than "centroid", batched controllers or
disturbances, non-uniform wind-series time grids across the batch.
"""
from __future__ import annotations

import math

import jax
import numpy as np

from sims.controllers.arducopter import (
    ACC_CTRL_MAX,
    ACC_CTRL_MIN,
    ALTHOLD_LEAN_MIN,
    ALTHOLD_THR_MAX,
    CDEG,
    ArduAttitudeController,
    ArduPositionController,
)
from sims.controllers.fuzzy_position import FuzzyPositionController
from sims.controllers.qft_attitude import QFTAttitudeController
from sims.navigation import N_INIT_NORMALS, N_NORMALS
from sims.sensors import lowpass2p_coeffs
from sims.vehicle.params import GRAVITY, rotor_geometry

G = GRAVITY
STATUS_ATTITUDE, STATUS_POSITION, STATUS_NONFINITE, STATUS_SATURATED = 1, 2, 3, 4


# ============================================================================ noise
class GeneratorNoise:
    """Standard normals from a NumPy Generator (same distribution as sims.rng, other draws)."""

    def __init__(self, B, dtype, seed=0):
        self.B, self.dtype, self.rng = B, dtype, np.random.default_rng(seed)

    def normals(self, counter, stream, n):
        return self.rng.standard_normal((n, self.B), dtype=self.dtype)


_ROT = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def threefry2x32(k0, k1, x0, x1):
    """sims.rng.threefry2x32 on NumPy uint32 arrays (wrapping arithmetic)."""
    k0, k1 = np.asarray(k0, np.uint32), np.asarray(k1, np.uint32)
    x0 = np.broadcast_to(np.asarray(x0, np.uint32), k0.shape).copy()
    x1 = np.broadcast_to(np.asarray(x1, np.uint32), k0.shape).copy()
    ks = (k0, k1, k0 ^ k1 ^ _PARITY)
    x0 += ks[0]
    x1 += ks[1]
    for block in range(5):
        for r in _ROT[block % 2]:
            x0 += x1
            x1 = ((x1 << np.uint32(r)) | (x1 >> np.uint32(32 - r))) ^ x0
        x0 += ks[(block + 1) % 3]
        x1 += ks[(block + 2) % 3] + np.uint32(block + 1)
    return x0, x1


class ThreefryNoise:
    """sims.rng.normals replicated: the draws of sample ``ids[i]`` under ``key`` (as
    ``rollout(..., key, sample_ids=ids)`` derives them with ``fold_in``)."""

    def __init__(self, key, ids, dtype):
        from scipy.special import erfinv
        raw = np.asarray(jax.random.key_data(jax.vmap(lambda i: jax.random.fold_in(key, i))(
            jax.numpy.asarray(ids))))
        self.k0, self.k1 = raw[:, 0].astype(np.uint32), raw[:, 1].astype(np.uint32)
        self.dtype, self.erfinv = dtype, erfinv

    def normals(self, counter, stream, n):
        words = []
        for j in range((n + 1) // 2):
            a, b = threefry2x32(self.k0, self.k1, np.uint32(counter), np.uint32(stream * 65536 + j))
            words += [a, b]
        w = np.stack(words[:n])
        one = ((w >> np.uint32(9)) | np.uint32(0x3F800000)).view(np.float32)
        u = ((one - np.float32(1.0)) * np.float32(2.0) - np.float32(1.0)) + np.float32(2.0 ** -23)
        u = u.astype(self.dtype)
        return np.sqrt(2.0).astype(self.dtype) * self.erfinv(u).astype(self.dtype)


# ============================================================================ building blocks
def lowpass_alpha(dt, fc):
    """sims.controllers.discrete.lowpass_alpha on floats."""
    fc = float(fc)
    return dt / (dt + 1.0 / (2.0 * math.pi * fc)) if fc > 0 else 1.0


def _safe_sqrt(x):
    return np.where(x > 0, np.sqrt(np.where(x > 0, x, 1.0)), 0.0)


def sqrt_controller(error, p, lim, dt):
    """AP_Math sqrt_controller (sims.controllers.discrete) on arrays; ``p``/``lim`` broadcast."""
    p, lim = np.asarray(p, error.dtype), np.asarray(lim, error.dtype)
    lim_on, p_on = lim > 0, p != 0
    lim_s, p_s = np.where(lim_on, lim, 1.0).astype(error.dtype), np.where(p_on, p, 1.0).astype(error.dtype)
    linear_dist = np.where(p_on, lim_s / p_s ** 2, 0.0).astype(error.dtype)
    mag = np.abs(error)
    root = _safe_sqrt(2.0 * lim_s * (mag - linear_dist / 2.0))
    rate = np.where(lim_on, np.where(mag > linear_dist, np.sign(error) * root, error * p), error * p)
    if dt is not None and dt > 0:
        rate = np.clip(rate, -mag / dt, mag / dt)
    return rate


def inv_sqrt_controller(output, p, d_max):
    """AP_Math inv_sqrt_controller on floats (constants of the shared parameters)."""
    if d_max > 0:
        if p == 0:
            return output ** 2 / (2.0 * d_max)
        if abs(output) < d_max / p:
            return output / p
        return math.copysign(1.0, output) * (0.5 * d_max / p ** 2 + output ** 2 / (2.0 * d_max)) \
            if output != 0 else 0.0
    return output / p if p != 0 else 0.0


def safe_norm(v):
    """Length over the leading axis (components first), 0 at the zero vector."""
    n2 = np.sum(v * v, axis=0)
    pos = n2 > 0
    return np.where(pos, np.sqrt(np.where(pos, n2, 1.0)), 0.0)


def limit_length(v, max_length):
    n = safe_norm(v)
    limited = (n > max_length) & (n > 0)
    scale = np.where(limited, max_length / np.where(limited, n, 1.0), 1.0)
    return v * scale, limited


def limit_accel_xy(vel, accel, accel_max):
    """AP_Math limit_accel_xy on (2, B) vectors (sims.controllers.discrete)."""
    am_on = accel_max > 0
    am = np.where(am_on, accel_max, 1.0)
    over = am_on & (np.sum(accel * accel, axis=0) > am ** 2)
    simple, _ = limit_length(accel, am)
    vn = safe_norm(vel)
    moving = vn > 0
    u = vel / np.where(moving, vn, 1.0)
    a_dir = np.sum(u * accel, axis=0)
    cross, cross_lim = limit_length(accel - u * a_dir, am)
    a_dir_max = _safe_sqrt(am ** 2 - np.sum(cross * cross, axis=0))
    a_dir = np.where(cross_lim, 0.0, np.clip(a_dir, -a_dir_max, a_dir_max))
    shaped = cross + u * a_dir
    return np.where(over, np.where(moving, shaped, simple), accel), over


def _wrap_mod(a):
    """Wrap to [-pi, pi) with a modulo (fuzzy_position.wrap_angle, arducopter._wrap_pi)."""
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


def _wrap_round(a):
    """sims.sensors._wrap."""
    return a - (2 * math.pi) * np.round(a * (1 / (2 * math.pi)))


def _f(x):
    return float(np.asarray(x))


class PID:
    """AC_PID (sims.controllers.ac_pid.pid_step) on arrays of shape ``shape`` + (B,); gains may
    be per-axis columns."""

    def __init__(self, g, dt, shape, dtype):
        def col(v):
            a = np.asarray(v, float)
            return np.asarray(a.reshape(shape + (1,)) if shape else a, dtype)
        self.kp, self.ki, self.kd, self.ff = (col(getattr(g, k)) for k in ("kp", "ki", "kd", "ff"))
        self.imax = col(g.imax)
        alpha = np.vectorize(lambda f: lowpass_alpha(dt, f), otypes=[float])
        self.a_t, self.a_e, self.a_d = (col(alpha(np.asarray(getattr(g, k), float)))
                                        for k in ("fltt_hz", "flte_hz", "fltd_hz"))
        self.ki_on = self.ki != 0
        self.dt = dt
        self.started = False
        self.target = self.error = self.deriv = self.integ = 0.0

    def step(self, target, meas, limit=False):
        dt = self.dt
        if self.started:
            t_f = self.target + self.a_t * (target - self.target)
            e_f = self.error + self.a_e * ((t_f - meas) - self.error)
            d_f = self.deriv + self.a_d * ((e_f - self.error) / dt - self.deriv)
        else:
            t_f = target + 0.0 * meas
            e_f = t_f - meas
            d_f = np.zeros_like(e_f)
        integ = self.integ
        unwinding = ((integ > 0) & (e_f < 0)) | ((integ < 0) & (e_f > 0))
        grow = ~np.asarray(limit, bool) | unwinding
        i_new = np.clip(np.where(grow, integ + e_f * self.ki * dt, integ), -self.imax, self.imax)
        i_new = np.where(self.ki_on, i_new, 0.0).astype(e_f.dtype)
        out = self.kp * e_f + i_new + self.kd * d_f + self.ff * t_f
        self.target, self.error, self.deriv, self.integ, self.started = t_f, e_f, d_f, i_new, True
        return out


# ============================================================================ controllers
class QFTAttitude:
    """sims.controllers.qft_attitude.QFTAttitudeController.step, roll/pitch stacked (2, B)."""

    every_tick = False

    def __init__(self, c: QFTAttitudeController, dt, B, dtype):
        from qftjax.linear.kernels import tustin, tustin_constant
        pw = None if c.prewarp_rad_s is None else _f(c.prewarp_rad_s)
        self.c = tustin_constant(dt, pw, xp=np) if pw is not None else 2.0 / dt
        bz, az = tustin(np.asarray(c.pf_num, float), np.asarray(c.pf_den, float), dt, pw, xp=np)
        self.bz, self.az = [float(v) for v in bz], [float(v) for v in az]
        self.n = len(self.az) - 1
        self.wf = 2.0 * math.pi * _f(c.filter_hz)
        self.a = self.wf / self.c
        self.kp, self.ki, self.kd = _f(c.kp), _f(c.ki), _f(c.kd)
        tm = np.asarray(c.torque_max_nm, float)
        self.tau_rp, self.tau_y = float(tm[0]), float(tm[2])
        self.tau2 = np.asarray(tm[:2], dtype)[:, None]
        self.imax = _f(c.integrator_max_nm)
        self.yaw_torque = _f(c.yaw_torque_nm)
        self.mode = c.filter_mode
        self.yaw = PID(c.yaw, dt, (), dtype)
        z = np.zeros((2, B), dtype)
        self.pf = [z.copy() for _ in range(self.n)]
        self.e_prev, self.ef_prev, self.d, self.integ = z.copy(), z.copy(), z.copy(), z.copy()
        self.yaw_sat = np.zeros(B, bool)
        self.started = False

    def _df2t_step(self, x):
        b, a, s, n = self.bz, self.az, self.pf, self.n
        y = b[0] * x + (s[0] if n else 0.0)
        self.pf = [((s[i + 1] if i + 1 < n else 0.0) + b[i + 1] * x - a[i + 1] * y) for i in range(n)]
        return y

    def _df2t_steady(self, x):
        b, a, n = self.bz, self.az, self.n
        y = (sum(b) / sum(a)) * x
        cols, nxt = [None] * n, 0.0
        for i in reversed(range(n)):
            nxt = nxt + b[i + 1] * x - a[i + 1] * y
            cols[i] = nxt
        return cols

    def step(self, euler, rates, sp):
        a, wf, c = self.a, self.wf, self.c
        ref_in = np.stack([sp[0], sp[1]])
        if not self.started:
            self.pf = self._df2t_steady(ref_in)
        r = self._df2t_step(ref_in)
        e = r - euler[:2]
        if self.started:
            e_prev, ef_prev = self.e_prev, self.ef_prev
        else:
            e_prev, ef_prev = e, e
        e_f = ((1 - a) * ef_prev + a * (e + e_prev)) / (1 + a)
        d = (wf * (e - e_prev) + (1 - a) * self.d) / (1 + a)
        x, x_prev = (e_f, ef_prev) if self.mode == "error" else (e, e_prev)
        di = self.ki / c * (x + x_prev)
        u_lin = self.kp * x + self.kd * d
        tau = self.tau2
        u_try = u_lin + self.integ + di
        hold = (np.abs(u_try) > tau) & (np.sign(di) == np.sign(u_try))
        integ = np.clip(np.where(hold, self.integ, self.integ + di), -self.imax, self.imax)
        u_rp = np.clip(u_lin + integ, -tau, tau)
        y_out = self.yaw.step(sp[2], rates[2], limit=self.yaw_sat)
        u_y_raw = y_out * self.yaw_torque
        u_y = np.clip(u_y_raw, -self.tau_y, self.tau_y)
        self.e_prev, self.ef_prev, self.d, self.integ = e, e_f, d, integ
        self.yaw_sat = np.abs(u_y_raw) >= self.tau_y
        self.started = True
        return u_rp[0], u_rp[1], u_y


class FuzzyPosition:
    """sims.controllers.fuzzy_position.FuzzyPositionController.step with the three Mamdani maps
    (qftjax.fuzzy, exact centroid) evaluated together on (3, B) arrays (axis x, y, z)."""

    every_tick = False
    reads_acc = False

    def __init__(self, c: FuzzyPositionController, B, dtype):
        axes = (c.x, c.y, c.z)
        for a in axes:
            if a.defuzz != "centroid":
                raise NotImplementedError(f"numpy reference: defuzz {a.defuzz!r} (centroid only)")
        col = lambda f: np.asarray([np.asarray(f(a), float) for a in axes], dtype)  # noqa: E731
        # layout: small axes first, batch last; per-axis constants as (..., 3, 1) columns
        self.err_bp = col(lambda a: a.err_bp).T[:, :, None]    # (5, 3, 1)
        self.rate_bp = col(lambda a: a.rate_bp).T[:, :, None]
        self.out_bp = col(lambda a: a.out_bp).T[:, :, None]
        self.err_gain = col(lambda a: a.err_gain)[:, None]     # (3, 1)
        self.rate_gain = col(lambda a: a.rate_gain)[:, None]
        self.out_gain = col(lambda a: a.out_gain)[:, None]
        self.out_offset = col(lambda a: a.out_offset)[:, None]
        rng = np.asarray([a.out_range for a in axes], float)
        bp = np.asarray(self.out_bp[:, :, 0], float)
        self.lo = np.minimum(rng[:, 0], bp[0]).astype(dtype)[:, None]     # qftjax.fuzzy.universe
        self.hi = np.maximum(rng[:, 1], bp[4]).astype(dtype)[:, None]
        self.mid = ((rng[:, 0] + rng[:, 1]) / 2.0).astype(dtype)[:, None]
        # rule consequents: per axis and output label, the flat (error, rate) indices
        self.rules = [[[i * 5 + j for i in range(5) for j in range(5) if a.rules[i][j] + 2 == k]
                       for k in range(5)] for a in axes]
        self.same_rules = all(r == self.rules[0] for r in self.rules)
        self.yaw_p = _f(c.yaw_p)
        self.ki = None if c.ki is None else np.asarray(c.ki, dtype)[:, None]
        self.i_limit = None if c.i_limit is None else np.asarray(c.i_limit, dtype)[:, None]
        self.ff = None if c.ff is None else [float(v) for v in np.asarray(c.ff)]
        self.ff_mass = None if c.ff_mass_kg is None else _f(c.ff_mass_kg)
        self.integ = np.zeros((3, B), dtype) if c.ki is not None else None
        self.dtype = dtype

    @staticmethod
    def _memberships(bp, x):
        """(5, 3, B) memberships of x (3, B) on per-axis breakpoints bp (5, 3, 1)."""
        d = bp[1:] - bp[:-1]
        up = (x - bp[:-1]) / d
        down = (bp[1:] - x) / d
        return np.clip(np.concatenate([down[:1], np.minimum(up[:-1], down[1:]), up[-1:]]), 0.0, 1.0)

    def _levels(self, firing):
        """Clip level per output label (5, 3, B) from the (25, 3, B) firing strengths."""
        z = np.zeros_like(firing[0])
        if self.same_rules:
            return np.stack([np.max(firing[idx], axis=0) if idx else z for idx in self.rules[0]])
        return np.stack([np.stack([np.max(firing[idx, a], axis=0) if idx else z[a]
                                   for a, idx in enumerate(lab)], axis=0)
                         for lab in zip(*self.rules)])

    def infer(self, err, rate):
        """Physical outputs (3, B) of the three maps (qftjax.fuzzy FuzzyController.__call__)."""
        mu_e = self._memberships(self.err_bp, self.err_gain * err)
        mu_r = self._memberships(self.rate_bp, self.rate_gain * rate)
        firing = np.minimum(mu_e[:, None], mu_r[None, :]).reshape((25,) + err.shape)
        lv = self._levels(firing)
        # qftjax.fuzzy.envelope: in partition interval i the vertex parameters t are
        # {0, 1-A, B, 1/2, A, 1-B, 1} (A, B in [0, 1] the clip levels of labels i, i+1), sorted; as
        # min(A, 1-A) <= 1/2 <= max(A, 1-A) (exactly, also in floating point), the sort is two
        # 2-element sorts (the same values as the JAX side's sorting network)
        A, Bl = lv[:-1], lv[1:]                                 # (4, 3, B)
        a_lo, a_hi = np.minimum(A, 1.0 - A), np.maximum(A, 1.0 - A)
        b_lo, b_hi = np.minimum(Bl, 1.0 - Bl), np.maximum(Bl, 1.0 - Bl)
        tm = np.stack([np.minimum(a_lo, b_lo), np.maximum(a_lo, b_lo), np.minimum(a_hi, b_hi),
                       np.maximum(a_hi, b_hi)], axis=1)        # (4, 4, 3, B): t_1, t_2, t_4, t_5
        mu_m = np.maximum(np.minimum(A[:, None], 1.0 - tm), np.minimum(Bl[:, None], tm))
        half = np.maximum(np.minimum(A, 0.5), np.minimum(Bl, 0.5))
        b0, b1 = self.out_bp[:-1], self.out_bp[1:]              # (4, 3, 1)
        y_m = b0[:, None] * (1.0 - tm) + b1[:, None] * tm
        y_h = b0 * 0.5 + b1 * 0.5
        shp = A.shape
        bc = lambda v: np.broadcast_to(v, shp)  # noqa: E731
        # per interval: t = 0 (mu A, y p_i), t_1, t_2, 1/2, t_4, t_5, t = 1 (mu B, y p_{i+1})
        x = np.stack([bc(b0), y_m[:, 0], y_m[:, 1], bc(y_h), y_m[:, 2], y_m[:, 3], bc(b1)], axis=1)
        m = np.stack([A, mu_m[:, 0], mu_m[:, 1], half, mu_m[:, 2], mu_m[:, 3], Bl], axis=1)
        x = np.concatenate([np.broadcast_to(self.lo, shp[1:])[None], x.reshape((28,) + shp[1:]),
                            np.broadcast_to(self.hi, shp[1:])[None]])
        for i in range(1, x.shape[0]):                          # cummax: the JAX side's rounding
            np.maximum(x[i - 1], x[i], out=x[i])                # guard (a row loop: ufunc.accumulate
                                                                # along axis 0 is slow here)
        m = np.concatenate([lv[:1], m.reshape((28,) + shp[1:]), lv[-1:]])
        x0, x1, m0, m1 = x[:-1], x[1:], m[:-1], m[1:]
        h = x1 - x0
        area = np.sum(h * (m0 + m1), axis=0) / 2.0
        moment = np.sum(h * (x0 * (2.0 * m0 + m1) + x1 * (m0 + 2.0 * m1)), axis=0) / 6.0
        ok = area != 0
        cen = np.where(ok, moment / np.where(ok, area, 1.0), self.mid)
        return self.out_offset + self.out_gain * cen

    def step(self, obs, ref, dt):
        pos, vel, eu = obs["pos"], obs["vel"], obs["euler"]
        e = ref["pos"] - pos
        v = ref["vel"] - vel
        c, s = np.cos(eu[2]), np.sin(eu[2])
        err = np.stack([c * e[0] + s * e[1], -s * e[0] + c * e[1], e[2]])
        rate = np.stack([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])
        u = self.infer(err, rate)
        roll, pitch, thrust = -u[1], u[0], u[2]
        att = ref["use_att"]
        if self.ki is not None:
            ui = np.clip(self.integ + self.ki * err * dt, -self.i_limit, self.i_limit)
            ui = np.where(att, self.integ, ui)
            roll, pitch, thrust = roll - ui[1], pitch + ui[0], thrust + ui[2]
            self.integ = ui
        if self.ff is not None:
            a = ref["acc"]
            a_fwd = self.ff[0] * (c * a[0] + s * a[1])
            a_left = self.ff[1] * (-s * a[0] + c * a[1])
            p_ff = np.arctan(a_fwd / G)
            r_ff = np.arctan(-a_left * np.cos(p_ff) / G)
            roll, pitch, thrust = roll + r_ff, pitch + p_ff, thrust + self.ff[2] * self.ff_mass * a[2]
        roll = np.where(att, ref["euler"][0], roll)
        pitch = np.where(att, ref["euler"][1], pitch)
        yaw_rate = self.yaw_p * _wrap_mod(ref["yaw"] - eu[2])
        return roll, pitch, yaw_rate + 0.0 * roll, thrust


class ArduAttitude:
    """sims.controllers.arducopter.ArduAttitudeController.step, axes stacked (3, B)."""

    every_tick = False

    def __init__(self, c: ArduAttitudeController, dt, B, dtype):
        P = c.params
        g = lambda n: _f(getattr(P, n))  # noqa: E731
        from sims.controllers.ac_pid import PIDGains
        cols = {k: [g(f"{ax}_{n}") for ax in ("ATC_RAT_RLL", "ATC_RAT_PIT", "ATC_RAT_YAW")]
                for k, n in (("kp", "P"), ("ki", "I"), ("kd", "D"), ("imax", "IMAX"), ("fltt_hz", "FLTT"),
                             ("flte_hz", "FLTE"), ("fltd_hz", "FLTD"), ("ff", "FF"))}
        self.rate = PID(PIDGains(**{k: np.asarray(v) for k, v in cols.items()}), dt, (3,), dtype)
        self.tmax = np.asarray(c.torque_max_nm, dtype)[:, None]
        acc = np.asarray([g("ATC_ACCEL_R_MAX"), g("ATC_ACCEL_P_MAX"), g("ATC_ACCEL_Y_MAX")]) * CDEG
        self.acc = acc.astype(dtype)[:, None]
        self.acc_on = acc > 0
        self.tc = max(g("ATC_INPUT_TC"), 0.01)
        self.ff_on = g("ATC_RATE_FF_ENAB") > 0.5
        self.angp = np.asarray([g("ATC_ANG_RLL_P"), g("ATC_ANG_PIT_P"), g("ATC_ANG_YAW_P")], dtype)[:, None]
        lim = np.clip(acc / 2, ACC_CTRL_MIN, ACC_CTRL_MAX)
        self.lim = np.where(self.acc_on, lim, 0.0).astype(dtype)[:, None]
        self.dt = dt
        z = np.zeros((3, B), dtype)
        self.att_target, self.rate_ff, self.rate_target = z.copy(), z.copy(), z.copy()
        self.sat = np.zeros((3, B), bool)
        self.started = False

    def step(self, euler, rates, sp):
        dt = self.dt
        out = self.rate.step(self.rate_target, rates, limit=self.sat)
        torques = np.clip(out, -1.0, 1.0) * self.tmax
        att = euler
        tgt = self.att_target if self.started else att
        rate_ff = self.rate_ff if self.started else np.zeros_like(att)
        yaw_rate = sp[2]
        sp_rp = np.stack([sp[0], sp[1]])
        want = sqrt_controller(_wrap_mod(sp_rp - tgt[:2]), 1.0 / self.tc, self.acc[:2], dt)
        want = np.concatenate([want, (yaw_rate + 0.0 * att[2])[None]])
        acc = self.acc
        shaped = np.where(self.acc_on[:, None], np.clip(want, rate_ff - acc * dt, rate_ff + acc * dt), want)
        new_ff = shaped if self.ff_on else np.zeros_like(shaped)
        if not self.ff_on:
            tgt = np.concatenate([sp_rp, tgt[2:] + yaw_rate * dt])
        err = _wrap_mod(tgt - att)
        fb = np.where(self.acc_on[:, None], sqrt_controller(err, self.angp, self.lim, dt), self.angp * err)
        phi, th = tgt[0], tgt[1]
        sth, cph, sph, cth = np.sin(th), np.cos(phi), np.sin(phi), np.cos(th)
        body = np.stack([new_ff[0] - sth * new_ff[2], cph * new_ff[1] + sph * cth * new_ff[2],
                         -sph * new_ff[1] + cph * cth * new_ff[2]])
        self.rate_target = fb + body
        tgt = tgt + new_ff * dt
        tgt[2] = _wrap_mod(tgt[2])
        self.att_target, self.rate_ff, self.started = tgt, new_ff, True
        self.sat = np.abs(out) >= 1.0
        return torques[0], torques[1], torques[2]



def _filtered_error_and_derivative(s, k, err, dt, started):
    """AC_PID's input filter (alpha ``a_e``) on the error and its filtered derivative (``a_d``);
    the first update resets both (error unfiltered, derivative 0)."""
    if not started:
        return err, np.zeros_like(err)
    e = s["e"] + k["a_e"] * (err - s["e"])
    return e, s["d"] + k["a_d"] * ((e - s["e"]) / dt - s["d"])


class ArduPosition:
    """sims.controllers.arducopter.ArduPositionController (step and path_clock_rate)."""

    every_tick = True
    reads_acc = True

    def __init__(self, c: ArduPositionController, dt, B, dtype):
        P = c.params
        g = lambda n: _f(getattr(P, n))  # noqa: E731
        self.g = g
        self.dt, self.dtype = dt, dtype
        self.thr_hover, self.thrust_max = _f(c.thr_hover), _f(c.thrust_max_n)
        spd, acc = g("WPNAV_SPEED") / 100.0, g("WPNAV_ACCEL") / 100.0
        self.posxy_p, self.speed, self.accel = g("PSC_POSXY_P"), spd, acc
        self.err_xy_max = inv_sqrt_controller(spd, self.posxy_p, acc)
        posz_p, accz = g("PSC_POSZ_P"), g("WPNAV_ACCEL_Z") / 100.0
        up, dn = g("WPNAV_SPEED_UP") / 100.0, g("WPNAV_SPEED_DN") / 100.0
        self.posz_p, self.accel_z, self.up, self.dn = posz_p, accz, up, dn
        self.ez_lo, self.ez_hi = inv_sqrt_controller(-dn, posz_p, accz), inv_sqrt_controller(up, posz_p, accz)
        self.xy = dict(kp=g("PSC_VELXY_P"), ki=g("PSC_VELXY_I"), kd=g("PSC_VELXY_D"), ff=g("PSC_VELXY_FF"),
                       imax=g("PSC_VELXY_IMAX") / 100.0, a_e=lowpass_alpha(dt, g("PSC_VELXY_FLTE")),
                       a_d=lowpass_alpha(dt, g("PSC_VELXY_FLTD")))
        self.z = dict(kp=g("PSC_VELZ_P"), ki=g("PSC_VELZ_I"), kd=g("PSC_VELZ_D"), ff=g("PSC_VELZ_FF"),
                      imax=g("PSC_VELZ_IMAX") / 100.0, a_e=lowpass_alpha(dt, g("PSC_VELZ_FLTE")),
                      a_d=lowpass_alpha(dt, g("PSC_VELZ_FLTD")))
        from sims.controllers.ac_pid import PIDGains
        imax = max(g("PSC_ACCZ_IMAX"), self.thr_hover * 1000.0) * 0.001
        self.accz = PID(PIDGains(*(np.asarray(v) for v in (
            g("PSC_ACCZ_P") * 0.1, g("PSC_ACCZ_I") * 0.1, g("PSC_ACCZ_D") * 0.1, imax, g("PSC_ACCZ_FLTT"),
            g("PSC_ACCZ_FLTE"), g("PSC_ACCZ_FLTD"), 0.0))), dt, (), dtype)
        self.lean_cap = g("ANGLE_MAX") * CDEG
        self.a_lim = dt / (dt + max(g("ATC_ANG_LIM_TC"), 0.0))
        self.a_thr = lowpass_alpha(dt, _f(c.throttle_cutoff_hz))
        jerk = g("WPNAV_JERK")
        self.clock_tc = acc / jerk if jerk > 0 else 1.0
        z2, z = np.zeros((2, B), dtype), np.zeros(B, dtype)
        self.xy_s = dict(e=z2.copy(), d=z2.copy(), i=z2.copy())
        self.limit_xy = z2.copy()
        self.z_s = dict(e=z.copy(), d=z.copy(), i=z.copy())
        self.started = False
        self.vz_prev = z.copy()
        self.thr_lower, self.thr_upper = np.zeros(B, bool), np.zeros(B, bool)
        self.thr_f, self.lean_max = z.copy(), z.copy()
        self.track_err, self.vel_desired = np.zeros((3, B), dtype), np.zeros((3, B), dtype)
        self.track_scalar = np.ones(B, dtype)

    def path_clock_rate(self, obs, dt):
        vt = self.vel_desired
        n = safe_norm(vt)
        moving = n > 0
        n_s = np.where(moving, n, 1.0)
        d = vt / n_s
        e = np.sum(self.track_err * d, axis=0)
        v = np.sum(obs["vel"] * d, axis=0)
        raw = np.where(moving, np.clip(0.05 + (v - self.posxy_p * e) / n_s, 0.0, 1.0), 1.0)
        rate = self.track_scalar + (raw - self.track_scalar) * (dt / self.clock_tc)
        self.track_scalar = rate.astype(self.dtype)
        return self.track_scalar

    @staticmethod
    def _althold_lean_raw(thr):
        x = np.clip(thr / ALTHOLD_THR_MAX, 0.0, 1.0)
        inner = x < 1.0
        return np.where(inner, np.arccos(np.where(inner, x, 0.5)), 0.0)

    def step(self, obs, ref, dt):
        pos, vel = obs["pos"], obs["vel"]
        rpos, rvel, racc = ref["pos"], ref["vel"], ref["acc"]
        started = self.started
        # horizontal: AC_P_2D -> AC_PID_2D -> limit_accel_xy -> lean
        err_xy, _ = limit_length(rpos[:2] - pos[:2], self.err_xy_max)
        n = safe_norm(err_xy)
        nz = n > 0
        vcorr = err_xy / np.where(nz, n, 1.0) * np.where(nz, sqrt_controller(n, self.posxy_p, self.accel, None), 0.0)
        vcorr, _ = limit_length(vcorr, self.speed)
        k, s = self.xy, self.xy_s
        tgt, meas = vcorr + rvel[:2], vel[:2]
        e, d = _filtered_error_and_derivative(s, k, tgt - meas, dt, started)
        delta = e * k["ki"] * dt                       # AC_PID_2D::update_i
        i_new = s["i"] + delta
        shorten = np.sum(delta * self.limit_xy, axis=0) > 0
        i_lim, _ = limit_length(i_new, safe_norm(s["i"]))
        i_new, _ = limit_length(np.where(shorten, i_lim, i_new), k["imax"])
        acc_xy = k["kp"] * e + i_new + k["kd"] * d + k["ff"] * tgt + racc[:2]
        self.xy_s = dict(e=e, d=d, i=i_new)
        althold = self.lean_max if started else self._althold_lean_raw(self.thr_hover + 0.0 * pos[2])
        lean_max = np.minimum(np.maximum(althold, ALTHOLD_LEAN_MIN), self.lean_cap)
        acc_lim, limited = limit_accel_xy(rvel[:2] + 0.0 * pos[:2], acc_xy, G * np.tan(lean_max))
        self.limit_xy = np.where(limited, acc_xy, 0.0)
        yaw = obs["euler"][2]
        c, sn = np.cos(yaw), np.sin(yaw)
        a_fwd = c * acc_lim[0] + sn * acc_lim[1]
        a_left = -sn * acc_lim[0] + c * acc_lim[1]
        pitch = np.arctan(a_fwd / G)
        roll = np.arctan(-a_left * np.cos(pitch) / G)
        # vertical: AC_P_1D -> AC_PID_Basic -> AC_PID (ACCZ) -> throttle
        err_z = np.clip(rpos[2] - pos[2], self.ez_lo, self.ez_hi)
        vz_c = np.clip(sqrt_controller(err_z, self.posz_p, self.accel_z, None), -self.dn, self.up)
        k, s = self.z, self.z_s
        tgt, meas = vz_c + rvel[2], vel[2]
        e, d = _filtered_error_and_derivative(s, k, tgt - meas, dt, started)
        hold = (self.thr_lower & (e < 0)) | (self.thr_upper & (e > 0))
        i_new = np.where(hold, s["i"], np.clip(s["i"] + e * k["ki"] * dt, -k["imax"], k["imax"]))
        if k["ki"] == 0:
            i_new = np.zeros_like(i_new)
        az_t = k["kp"] * e + i_new + k["kd"] * d + k["ff"] * tgt + racc[2]
        self.z_s = dict(e=e, d=d, i=i_new)
        if obs.get("acc") is None:
            az_meas = (vel[2] - self.vz_prev) / dt if started else np.zeros_like(vel[2])
        else:
            az_meas = obs["acc"][2]
        thr = self.accz.step(az_t, az_meas, limit=self.thr_lower | self.thr_upper) + self.thr_hover
        lean_next = althold + self.a_lim * (self._althold_lean_raw(thr) - althold)
        eu = obs["euler"]
        cos_tilt = np.cos(eu[0]) * np.cos(eu[1])
        boost = 1.0 / np.clip(cos_tilt, 0.1, 1.0) * np.clip(10.0 * cos_tilt, 0.0, 1.0)
        thr_b = thr * boost
        thr_f = self.thr_f + self.a_thr * (thr_b - self.thr_f) if started else thr_b
        thr_out = np.clip(thr_f, 0.0, 1.0)
        self.started = True
        self.vz_prev = vel[2]
        self.thr_lower, self.thr_upper, self.thr_f, self.lean_max = thr_f <= 0.0, thr_f >= 1.0, thr_f, lean_next
        self.track_err = np.concatenate([err_xy, err_z[None]])
        self.vel_desired = rvel + 0.0 * pos
        return roll, pitch, np.zeros_like(roll), thr_out * self.thrust_max


def numpy_controllers(stack, dt, B, dtype):
    """(position, attitude) NumPy mirrors of a flown ControllerStack."""
    pos, att = stack.position, stack.attitude
    if isinstance(pos, FuzzyPositionController):
        p = FuzzyPosition(pos, B, dtype)
    elif isinstance(pos, ArduPositionController):
        p = ArduPosition(pos, dt, B, dtype)
    else:
        raise NotImplementedError(f"numpy reference: position controller {type(pos).__name__}")
    if isinstance(att, QFTAttitudeController):
        a = QFTAttitude(att, dt, B, dtype)
    elif isinstance(att, ArduAttitudeController):
        a = ArduAttitude(att, dt, B, dtype)
    else:
        raise NotImplementedError(f"numpy reference: attitude controller {type(att).__name__}")
    return p, a


# ============================================================================ navigation
class Navigation:
    """sims.navigation (sensor errors, per-axis Kalman filter). x (3 axes, 3 states, B); the
    covariance P (3, 3, 3) is shared by the batch (it depends on no sample)."""

    def __init__(self, cfg, pos0, vel0, n0, dtype):
        m = cfg
        self.dt = m.dt
        self.gps_every = int(round(m.rate_hz / m.gps_rate_hz))
        self.baro_every = int(round(m.rate_hz / m.baro_rate_hz))
        phi = lambda tau: math.exp(-m.dt / tau)  # noqa: E731
        self.phi_g, self.phi_b, self.phi_a = phi(m.gps_bias_tau_s), phi(m.baro_bias_tau_s), phi(m.accel_bias_tau_s)
        self.gb_sig = np.asarray([m.gps_bias_h_m, m.gps_bias_h_m, m.gps_bias_v_m], dtype)[:, None]
        self.gb_drive = (self.gb_sig * math.sqrt(1.0 - self.phi_g ** 2)).astype(dtype)
        self.bb_drive = m.baro_bias_m * math.sqrt(1.0 - self.phi_b ** 2)
        self.ab_drive = m.accel_bias_m_s2 * math.sqrt(1.0 - self.phi_a ** 2)
        self.sig_p = np.asarray([m.gps_h_noise_m, m.gps_h_noise_m, m.gps_v_noise_m], dtype)[:, None]
        self.m = m
        dt = m.dt
        self.F = np.array([[1.0, dt, -0.5 * dt ** 2], [0.0, 1.0, -dt], [0.0, 0.0, self.phi_a]])
        self.Fl = self.F.tolist()          # Python floats (no float64 promotion of float32 arrays)
        Gv = np.array([0.5 * dt ** 2, dt, 0.0])
        self.Q = np.outer(Gv, Gv) * m.accel_noise_m_s2 ** 2
        self.Q[2, 2] += m.accel_bias_m_s2 ** 2 * (1.0 - self.phi_a ** 2)
        rh = m.gps_h_noise_m ** 2 + m.gps_bias_h_m ** 2
        rv = m.gps_v_noise_m ** 2 + m.gps_bias_v_m ** 2
        self.r_pos = (rh, rh, rv)
        self.r_vel = m.gps_vel_noise_m_s ** 2
        self.r_baro = m.baro_noise_m ** 2 + m.baro_bias_m ** 2
        # state: sensor errors (true), filter mean, shared covariance, tick
        self.gps_bias = self.gb_sig * n0[0:3]
        self.baro_bias = m.baro_bias_m * n0[3]
        self.acc_bias = m.accel_bias_m_s2 * n0[4:7]
        self.imu = np.zeros_like(pos0)
        self.x = np.stack([pos0, vel0, np.zeros_like(pos0)], axis=1)      # (3 axes, 3, B)
        P0 = np.diag([m.init_pos_sigma_m ** 2, m.init_vel_sigma_m_s ** 2, m.accel_bias_m_s2 ** 2])
        self.P = np.broadcast_to(P0, (3, 3, 3)).copy()
        self.tick = 0
        self.dtype = dtype

    @staticmethod
    def _update(x, P, i, y, r, on):
        """Scalar Kalman update of one axis (x (3, B), P (3, 3) shared) with state i."""
        if not on:
            return x, P
        s = P[i, i] + r
        k = P[:, i] / s
        xn = x + k.astype(x.dtype)[:, None] * (y - x[i])
        Pn = P - np.outer(k, P[i, :])
        return xn, 0.5 * (Pn + Pn.T)

    def step(self, pos, vel, acc, w):
        """One estimator tick (sims.navigation.step); w (17, B). Returns (pos_est, vel_est)."""
        dt, F, Fl = self.dt, self.F, self.Fl
        gps_bias = self.phi_g * self.gps_bias + self.gb_drive * w[6:9]
        baro_bias = self.phi_b * self.baro_bias + self.bb_drive * w[10]
        x, P = self.x, self.P
        if self.tick != 0:
            u = self.imu
            x = np.stack([Fl[0][0] * x[:, 0] + Fl[0][1] * x[:, 1] + Fl[0][2] * x[:, 2] + (0.5 * dt ** 2) * u,
                          Fl[1][0] * x[:, 0] + Fl[1][1] * x[:, 1] + Fl[1][2] * x[:, 2] + dt * u,
                          Fl[2][0] * x[:, 0] + Fl[2][1] * x[:, 1] + Fl[2][2] * x[:, 2] + 0.0 * u], axis=1)
            P = np.einsum("ij,ajk,lk->ail", F, P, F) + self.Q
        gps_on = self.tick % self.gps_every == 0
        baro_on = self.tick % self.baro_every == 0
        if gps_on or baro_on:
            y_pos = pos + gps_bias + self.sig_p * w[0:3]
            y_vel = vel + self.m.gps_vel_noise_m_s * w[3:6]
            y_baro = pos[2] + baro_bias + self.m.baro_noise_m * w[9]
            xs, Ps = [], []
            for a in range(3):
                xa, Pa = self._update(x[a], P[a], 0, y_pos[a], self.r_pos[a], gps_on)
                xa, Pa = self._update(xa, Pa, 1, y_vel[a], self.r_vel, gps_on)
                if a == 2:
                    xa, Pa = self._update(xa, Pa, 0, y_baro, self.r_baro, baro_on)
                xs.append(xa)
                Ps.append(Pa)
            x, P = np.stack(xs), np.stack(Ps)
        acc_bias = self.phi_a * self.acc_bias + self.ab_drive * w[14:17]
        self.imu = acc + self.acc_bias + self.m.accel_noise_m_s2 * w[11:14]
        self.gps_bias, self.baro_bias, self.acc_bias = gps_bias, baro_bias, acc_bias
        self.x, self.P = x.astype(self.dtype, copy=False), P
        self.tick += 1
        return self.x[:, 0], self.x[:, 1]


# ============================================================================ the closed loop
def _np(a, dtype=None):
    a = np.asarray(a)
    return a.astype(dtype) if dtype is not None and np.issubdtype(a.dtype, np.floating) else a


class FlownNumpySim:
    """The batched closed loop of :func:`sims.rollout.rollout` in NumPy (see the module doc).

    ``params`` (VehicleParams, batch B), ``wind`` (WindCases, batch B), ``stack`` (a flown
    ControllerStack: fuzzy + QFT or ArduCopter), ``ref_tab`` (:func:`sims.rollout.reference_table`
    of the flight), ``dist`` (Disturbance), ``cfg`` (SimConfig), ``sensors``, ``navigation``
    (NavigationConfig or None). ``noise``: "generator" or "threefry" (then ``key`` and
    ``sample_ids`` as passed to ``rollout``). ``record``: keep the per-position-tick series
    (as ``RolloutResult.series`` with ``record_every = 1``)."""

    def __init__(self, params, wind, stack, ref_tab, dist, cfg, sensors, navigation=None, *,
                 dtype=np.float32, noise="generator", key=None, sample_ids=None, seed=0, record=False):
        self.dtype = dtype
        self.cfg, self.scfg = cfg, sensors
        self.dt = cfg.dt_att
        self.ratio = cfg.ratio
        self.sub = cfg.substeps
        self.gimbal = cfg.mode == "gimbal"
        self.record = record
        p = {k: _np(getattr(params, k), dtype) for k in ("mass", "ixx", "iyy", "izz", "arm", "b", "d", "tau_m",
                                                        "drag_lin_xy", "drag_lin_z", "drag_quad_xy", "drag_quad_z",
                                                        "rotor_inertia", "omega_min", "omega_max")}
        self.p = p
        B = p["mass"].shape[0]
        self.B = B
        xy, spin = rotor_geometry(params.frame)
        self.xy, self.spin = xy, spin
        self.rotor_inertia = bool(np.any(p["rotor_inertia"] != 0))
        self.k_mix = p["d"] / p["b"]
        self.lo2, self.hi2 = p["omega_min"] ** 2, p["omega_max"] ** 2
        self.inv_tau = 1.0 / p["tau_m"]
        # wind
        w = {k: _np(getattr(wind, k), dtype) for k in vars(wind)}
        self.w = w
        cs, sn = np.cos(w["mean_dir"]), np.sin(w["mean_dir"])
        self.cs, self.sn = cs, sn
        self.shear = bool(np.any(w["shear_exp"] > 0))
        self.gust = bool(np.any(w["gust_amp"] != 0))
        self.wind_series = bool(np.any(w["series_v"] != 0))
        if self.wind_series and not np.all(w["series_t"] == w["series_t"][:1]):
            raise NotImplementedError("numpy reference: per-sample wind-series time grids")
        self.turb = cfg.turbulence
        self.dry = w["x0"].T.copy()                  # (5, B)
        # disturbance (shared scalars)
        self.dist = dist
        self.dist_force = bool(np.any(np.asarray(dist.force_w) != 0) or np.any(np.asarray(dist.torque_b) != 0))
        self.dist_mass = bool(np.asarray(dist.mass) > 0)
        if any(np.ndim(getattr(dist, k)) > (1 if k in ("force_w", "torque_b") else 0)
               for k in ("force_w", "torque_b", "mass", "on_s", "off_s")):
            raise NotImplementedError("numpy reference: batched disturbances")
        dxy, _ = rotor_geometry(dist.frame)
        am = _f(dist.arm_m)
        self.point_b = (am * float(dxy[dist.rotor - 1, 0]), am * float(dxy[dist.rotor - 1, 1]), 0.0)
        # reference table (attitude-tick rows)
        self.tab = {"pos": _np(ref_tab.pos, dtype), "vel": _np(ref_tab.vel, dtype), "acc": _np(ref_tab.acc, dtype),
                    "yaw": _np(ref_tab.yaw, dtype), "euler": _np(ref_tab.euler, dtype),
                    "use_att": np.asarray(ref_tab.use_attitude_ref)}
        self.n_rows = self.tab["pos"].shape[0]
        # sensors
        self.noisy = cfg.sensor_noise and sensors.noisy
        self.sig = [float(s) for s in sensors.sigmas()]
        self.alpha = sensors.lowpass_alpha(self.dt)
        self.gyro_c = lowpass2p_coeffs(cfg.att_rate_hz, sensors.gyro_filter_hz)
        self.acc_c = lowpass2p_coeffs(cfg.att_rate_hz, sensors.accel_filter_hz)
        # noise source
        if noise == "threefry":
            self.noise = ThreefryNoise(jax.random.key(0) if key is None else key,
                                       np.arange(B) if sample_ids is None else sample_ids, dtype)
        else:
            self.noise = GeneratorNoise(B, dtype, seed)
        # controllers
        self.pos_c, self.att_c = numpy_controllers(stack, self.dt, B, dtype)
        self.every = self.pos_c.every_tick
        self.path_clock = isinstance(self.pos_c, ArduPosition)
        self.nav_on = navigation is not None and navigation.enabled
        self.senses_acc = self.nav_on and self.pos_c.reads_acc
        # initial state: hover at the first reference row (sims.rollout)
        om = np.sqrt(p["mass"] * G / (4 * p["b"]))
        z = np.zeros(B, dtype)
        yaw0 = float(self.tab["yaw"][0])
        cy, sy = math.cos(yaw0 / 2), math.sin(yaw0 / 2)
        p0 = self.tab["pos"][0]
        self.x = np.stack([z + p0[0], z + p0[1], z + p0[2], z, z, z, z + cy, z, z, z + sy, z, z, z,
                           om, om, om, om]).astype(dtype)
        self.eu = np.stack(self._euler(self.x))
        self.filt = self.eu.copy()
        self.gyro_d = (np.zeros((3, B), dtype), np.zeros((3, B), dtype))
        self.acc_d = (np.zeros((3, B), dtype), np.zeros((3, B), dtype))
        self.vel_prev = self.x[3:6].copy()
        self.sp = (z, z, z, p["mass"] * G)
        self.status = np.zeros(B, np.int32)
        self.fail_t = np.full(B, np.inf, dtype)
        self.m = dict(att_abs=np.zeros((2, B), dtype), att_sq=np.zeros((2, B), dtype),
                      pos_abs=np.zeros((3, B), dtype), pos_sq=np.zeros((3, B), dtype),
                      sat=z.copy(), ticks=z.copy())
        if self.nav_on:
            n0 = self.noise.normals(0, 4, N_INIT_NORMALS)
            self.nav = Navigation(navigation, self.x[0:3].copy(), self.x[3:6].copy(), n0, dtype)
            self.nav_vel_prev = self.x[3:6].copy()
        self.held_pv = (self.x[0:3].copy(), self.x[3:6].copy())
        self.path_t = -np.ones(B, dtype)
        self.max_tilt = math.radians(cfg.max_tilt_deg)
        self.rec = {k: [] for k in ("pos", "vel", "euler", "rates", "rotor", "sp", "ref_pos", "est_pos")}
        self.k = 0

    # ---------------------------------------------------------------- model pieces
    @staticmethod
    def _euler(x):
        qw, qx, qy, qz = x[6], x[7], x[8], x[9]
        return (np.arctan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy)),
                np.arcsin(np.clip(2 * (qw * qy - qz * qx), -1.0, 1.0)),
                np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)))

    @staticmethod
    def _lin(coefs, vals):
        """sum c_i v_i over the non-zero coefficients (±1 as add/subtract)."""
        out = None
        for c, v in zip(coefs, vals):
            c = float(c)
            if c == 0:
                continue
            term = v if c == 1 else (-v if c == -1 else c * v)
            out = term if out is None else (out + v if c == 1 else (out - v if c == -1 else out + c * v))
        return out

    def deriv(self, x, cmd, wind, env):
        p = self.p
        px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, *om = x
        R00 = 1 - 2 * (qy * qy + qz * qz); R01 = 2 * (qx * qy - qw * qz); R02 = 2 * (qx * qz + qw * qy)  # noqa: E702
        R10 = 2 * (qx * qy + qw * qz); R11 = 1 - 2 * (qx * qx + qz * qz); R12 = 2 * (qy * qz - qw * qx)  # noqa: E702
        R20 = 2 * (qx * qz - qw * qy); R21 = 2 * (qy * qz + qw * qx); R22 = 1 - 2 * (qx * qx + qy * qy)  # noqa: E702
        w2 = [o * o for o in om]
        f = [p["b"] * s for s in w2]
        T = f[0] + f[1] + f[2] + f[3]
        xy, spin = self.xy, self.spin
        tx = p["arm"] * self._lin(xy[:, 1], f)
        ty = -p["arm"] * self._lin(xy[:, 0], f)
        tz = -p["d"] * self._lin(spin, w2)
        it = self.inv_tau
        rdot = [(cmd[i] - om[i]) * it for i in range(4)]
        if self.rotor_inertia:
            h_r = p["rotor_inertia"] * self._lin(spin, om)
            h_r_dot = p["rotor_inertia"] * self._lin(spin, rdot)
        if env is not None:                      # external force/torque, hanging mass
            fw, tb, pfw, pb = env
            fpb = (R00 * pfw[0] + R10 * pfw[1] + R20 * pfw[2], R01 * pfw[0] + R11 * pfw[1] + R21 * pfw[2],
                   R02 * pfw[0] + R12 * pfw[1] + R22 * pfw[2])
            tx = tx + tb[0] + (pb[1] * fpb[2] - pb[2] * fpb[1])
            ty = ty + tb[1] + (pb[2] * fpb[0] - pb[0] * fpb[2])
            tz = tz + tb[2] + (pb[0] * fpb[1] - pb[1] * fpb[0])
        if self.gimbal:
            fr = self.cfg.gimbal_friction
            tx, ty, tz = tx - fr * wx, ty - fr * wy, tz - fr * wz
        Ix, Iy, Iz = p["ixx"], p["iyy"], p["izz"]
        gx = wy * (Iz * wz) - wz * (Iy * wy)
        gy = wz * (Ix * wx) - wx * (Iz * wz)
        gz = wx * (Iy * wy) - wy * (Ix * wx)
        if self.rotor_inertia:
            gx, gy, gz = gx + wy * h_r, gy - wx * h_r, gz + h_r_dot
        dwx, dwy, dwz = (tx - gx) / Ix, (ty - gy) / Iy, (tz - gz) / Iz
        dq = (-0.5 * (qx * wx + qy * wy + qz * wz), 0.5 * (qw * wx + qy * wz - qz * wy),
              0.5 * (qw * wy - qx * wz + qz * wx), 0.5 * (qw * wz + qx * wy - qy * wx))
        if self.gimbal:
            zero = np.zeros_like(vx)
            lin = (zero, zero, zero, zero, zero, zero)
        else:
            rx, ry, rz = vx - wind[0], vy - wind[1], vz - wind[2]
            bx = R00 * rx + R10 * ry + R20 * rz
            by = R01 * rx + R11 * ry + R21 * rz
            bz = R02 * rx + R12 * ry + R22 * rz
            fbx = -(p["drag_lin_xy"] * bx + p["drag_quad_xy"] * np.abs(bx) * bx)
            fby = -(p["drag_lin_xy"] * by + p["drag_quad_xy"] * np.abs(by) * by)
            fbz = -(p["drag_lin_z"] * bz + p["drag_quad_z"] * np.abs(bz) * bz) + T
            m = p["mass"]
            ax = R00 * fbx + R01 * fby + R02 * fbz
            ay = R10 * fbx + R11 * fby + R12 * fbz
            az = R20 * fbx + R21 * fby + R22 * fbz
            if env is not None:
                ax, ay, az = ax + (fw[0] + pfw[0]), ay + (fw[1] + pfw[1]), az + (fw[2] + pfw[2])
            lin = (vx, vy, vz, ax / m, ay / m, az / m - G)
        return np.stack([*lin, *dq, dwx, dwy, dwz, *rdot])

    def integrate(self, x, cmd, wind, env):
        """RK4 substeps with the rotor commands, wind and disturbance held over the tick."""
        h = self.dt / self.sub
        for _ in range(self.sub):
            k1 = self.deriv(x, cmd, wind, env)
            k2 = self.deriv(x + (h / 2) * k1, cmd, wind, env)
            k3 = self.deriv(x + (h / 2) * k2, cmd, wind, env)
            k4 = self.deriv(x + h * k3, cmd, wind, env)
            x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        x[6:10] *= 1.0 / np.sqrt(np.sum(x[6:10] * x[6:10], axis=0))
        return x

    def mix(self, thrust, tau):
        p, xy, spin = self.p, self.xy, self.spin
        two_l = 2.0 * p["arm"]
        tz4k = tau[2] / (4.0 * self.k_mix)
        sq, sat = [], None
        for i in range(4):
            fi = thrust / 4.0
            if xy[i, 1] != 0:
                fi = fi + tau[0] * float(xy[i, 1]) / two_l
            if xy[i, 0] != 0:
                fi = fi - tau[1] * float(xy[i, 0]) / two_l
            fi = fi - float(spin[i]) * tz4k
            s = fi / p["b"]
            bad = (s < self.lo2) | (s > self.hi2)
            sat = bad if sat is None else sat | bad
            sq.append(np.sqrt(np.clip(s, self.lo2, self.hi2)))
        return sq, sat

    def wind_at(self, t, z):
        w, cs, sn = self.w, self.cs, self.sn
        U = w["mean_speed"]
        if self.shear:
            U = U * np.where(w["shear_exp"] > 0, (np.maximum(z, 0.5) / w["shear_href"]) ** w["shear_exp"], 1.0)
        wx, wy, wz = U * cs, U * sn, np.zeros_like(U)
        if self.turb:
            d = self.dry
            tu = d[0]
            tv = w["c_v"][:, 0] * d[1] + w["c_v"][:, 1] * d[2]
            tw = w["c_w"][:, 0] * d[3] + w["c_w"][:, 1] * d[4]
            wx, wy, wz = wx + tu * cs - tv * sn, wy + tu * sn + tv * cs, wz + tw
        if self.gust:
            tau = np.clip((t - w["gust_t0"]) / w["gust_dur"], 0.0, 1.0)
            shape = 0.5 * (1 - np.cos(2 * np.pi * tau))
            wx, wy, wz = (wx + shape * w["gust_amp"][:, 0], wy + shape * w["gust_amp"][:, 1],
                          wz + shape * w["gust_amp"][:, 2])
        if self.wind_series:
            ts, vs = w["series_t"][0], w["series_v"]
            K = ts.shape[0]
            i = int(np.clip(np.searchsorted(ts, t, side="right") - 1, 0, K - 2))
            a = float(np.clip((t - ts[i]) / (ts[i + 1] - ts[i]), 0.0, 1.0))
            wx, wy, wz = (wx + (vs[:, i, 0] + a * (vs[:, i + 1, 0] - vs[:, i, 0])),
                          wy + (vs[:, i, 1] + a * (vs[:, i + 1, 1] - vs[:, i, 1])),
                          wz + (vs[:, i, 2] + a * (vs[:, i + 1, 2] - vs[:, i, 2])))
        return wx, wy, wz

    def dist_terms(self, t):
        """Disturbance.terms(t) as Python floats (shared by the batch)."""
        d = self.dist
        on = _f(d.on_s) <= t < _f(d.off_s)
        fw = tuple(float(v) if on else 0.0 for v in np.asarray(d.force_w))
        tb = tuple(float(v) if on else 0.0 for v in np.asarray(d.torque_b))
        fz = 0.0
        if self.dist_mass:
            L, mass = _f(d.string_m), _f(d.mass)
            t1 = _f(d.release_s) + math.sqrt(2 * L / G)
            t2, t3 = t1 + _f(d.snatch_s), t1 + _f(d.hang_s)
            w = mass * G
            ramp = min(max(1 - (t - t3) / _f(d.removal_s), 0.0), 1.0)
            fz = 0.0 if t < t1 else (w if t < t3 else w * ramp)
            fz += mass * math.sqrt(2 * G * L) / _f(d.snatch_s) if t1 <= t < t2 else 0.0
        return fw, tb, (0.0, 0.0, -fz), self.point_b

    def ref_row(self, k):
        tab = self.tab
        i = min(k, self.n_rows - 1)
        return {"pos": tab["pos"][i][:, None], "vel": tab["vel"][i][:, None], "acc": tab["acc"][i][:, None],
                "yaw": tab["yaw"][i], "euler": tab["euler"][i][:, None], "use_att": bool(tab["use_att"][i])}

    def ref_at(self, tau):
        """sims.rollout.reference_at per sample (tau (B,) attitude ticks)."""
        tab, n = self.tab, self.n_rows
        tau = np.clip(tau, 0, n - 1)
        i0 = np.floor(tau).astype(np.int32)
        i1 = np.minimum(i0 + 1, n - 1)
        w = tau - i0.astype(tau.dtype)
        lerp = lambda a: (a[i0] + w[:, None] * (a[i1] - a[i0])).T  # noqa: E731
        return {"pos": lerp(tab["pos"]), "vel": lerp(tab["vel"]), "acc": lerp(tab["acc"]),
                "yaw": tab["yaw"][i0] + w * (tab["yaw"][i1] - tab["yaw"][i0]),
                "euler": lerp(tab["euler"]), "use_att": tab["use_att"][i0]}

    # ---------------------------------------------------------------- the schedule
    def observe(self, k, pos_tick):
        x = self.x
        noise = self.noise.normals(k, 0, 6) if self.noisy else None
        if self.noisy and pos_tick and not self.nav_on:
            noise = np.concatenate([noise, self.noise.normals(k // self.ratio, 2, 6)])
        if self.turb:
            w, d = self.w, self.dry
            n = self.noise.normals(k, 1, 5)
            u = w["ad_u"] * d[0] + w["ld_u"] * n[0]
            v = [w["ad_v"][:, i, 0] * d[1] + w["ad_v"][:, i, 1] * d[2] + w["ld_v"][:, i, 0] * n[1]
                 + w["ld_v"][:, i, 1] * n[2] for i in range(2)]
            ww = [w["ad_w"][:, i, 0] * d[3] + w["ad_w"][:, i, 1] * d[4] + w["ld_w"][:, i, 0] * n[3]
                  + w["ld_w"][:, i, 1] * n[4] for i in range(2)]
            self.dry = np.stack([u, *v, *ww])
        eu, rates, pos, vel = self.eu, x[10:13], x[0:3], x[3:6]
        if noise is not None:
            s = self.sig
            eu = eu + np.asarray(s[0:3], self.dtype)[:, None] * noise[0:3]
            rates = rates + np.asarray(s[3:6], self.dtype)[:, None] * noise[3:6]
            if noise.shape[0] > 6:
                pos = pos + np.asarray(s[6:9], self.dtype)[:, None] * noise[6:9]
                vel = vel + np.asarray(s[9:12], self.dtype)[:, None] * noise[9:12]
        de = eu - self.filt
        de[2] = _wrap_round(de[2])
        filt = self.filt + self.alpha * de
        gc = self.gyro_c
        if gc is not None:
            b0, b1, b2, a1, a2 = gc
            d1, d2 = self.gyro_d
            d0 = rates - d1 * a1 - d2 * a2
            rates, self.gyro_d = d0 * b0 + d1 * b1 + d2 * b2, (d0, d1)
        obs = {"pos": pos, "vel": vel, "euler": eu, "rates": rates, "acc": None}
        if self.senses_acc:
            a = (x[3:6] - self.vel_prev) / self.dt + self.nav.acc_bias
            if self.cfg.sensor_noise:
                a = a + (self.nav.m.accel_noise_m_s2 * math.sqrt(self.ratio)) * self.noise.normals(k, 5, 3)
            ac = self.acc_c
            if ac is not None:
                b0, b1, b2, a1, a2 = ac
                d1, d2 = self.acc_d
                d0 = a - d1 * a1 - d2 * a2
                a, self.acc_d = d0 * b0 + d1 * b1 + d2 * b2, (d0, d1)
            obs["acc"] = a - self.nav.x[:, 2]
        self.vel_prev = x[3:6]
        return obs, filt

    def navigate(self, kp, obs):
        x = self.x
        vel = x[3:6]
        acc = (vel - self.nav_vel_prev) / (self.dt * self.ratio)
        w = self.noise.normals(kp, 3, N_NORMALS)
        pe, ve = self.nav.step(x[0:3], vel, acc, w)
        self.nav_vel_prev = vel
        obs["pos"], obs["vel"] = pe, ve
        return obs

    def advance_path(self, obs):
        rate = self.pos_c.path_clock_rate(obs, self.dt)
        live = self.status == 0
        self.path_t = np.where(live, self.path_t + rate, self.path_t)
        return self.ref_at(self.path_t)

    def att_tick(self, k, ref, obs, filt):
        dt, p = self.dt, self.p
        t = k * dt
        sp = self.sp
        use_att = ref["use_att"]
        if np.any(use_att):
            sp = (np.where(use_att, ref["euler"][0], sp[0]), np.where(use_att, ref["euler"][1], sp[1]),
                  np.where(use_att, 0.0, sp[2]), np.where(use_att, p["mass"] * G, sp[3]))
        tau = self.att_c.step(obs["euler"], obs["rates"], sp)
        cmd, sat = self.mix(sp[3], tau)
        wind = self.wind_at(t, self.x[2])
        env = self.dist_terms(t) if self.dist_force or self.dist_mass else None
        xn = self.integrate(self.x, cmd, wind, env)
        # health (sims.rollout.tick.SampleRun.health)
        eu = np.stack(self._euler(xn))
        finite = np.isfinite(np.sum(xn * 0.0, axis=0))
        tilt_bad = (np.abs(eu[0]) > self.max_tilt) | (np.abs(eu[1]) > self.max_tilt)
        pe = xn[0:3] - ref["pos"]
        pos_bad = (np.sum(pe * pe, axis=0) > self.cfg.max_pos_err_m ** 2) & (not self.gimbal) & ~np.asarray(use_att)
        code = np.where(~finite, STATUS_NONFINITE, np.where(tilt_bad, STATUS_ATTITUDE,
                                                            np.where(pos_bad, STATUS_POSITION, 0)))
        alive = self.status == 0
        fails = alive & (code != 0)
        live = alive & ~fails
        lw = live.astype(self.dtype)
        m = self.m
        ea = np.stack([eu[0] - sp[0], eu[1] - sp[1]])
        m["att_abs"] += lw * np.abs(ea)
        m["att_sq"] += lw * ea * ea
        m["pos_abs"] += lw * np.abs(pe)
        m["pos_sq"] += lw * pe * pe
        m["sat"] += lw * sat
        m["ticks"] += lw
        if live.all():
            self.x, self.eu, self.filt = xn, eu, filt
        else:
            self.x = np.where(live, xn, self.x)
            self.eu = np.where(live, eu, self.eu)
            self.filt = np.where(live, filt, self.filt)
        self.status = np.where(fails, code, self.status).astype(np.int32)
        self.fail_t = np.where(fails, t + dt, self.fail_t)
        return sp

    def position_step(self, obs, ref, dt):
        self.sp = self.pos_c.step(obs, ref, dt)

    def pos_tick(self, kp):
        ratio = self.ratio
        k0 = kp * ratio
        ref = self.ref_row(k0)
        obs, filt = self.observe(k0, True)
        if self.nav_on:
            obs = self.navigate(kp, obs)
        if self.every:
            self.held_pv = (obs["pos"], obs["vel"])
        if self.path_clock:
            ref = self.advance_path(obs)
        self.position_step(obs, ref, self.dt if self.every else self.dt * ratio)
        sp = self.att_tick(k0, ref, obs, filt)
        for j in range(1, ratio):
            k = k0 + j
            ref = self.ref_row(k)
            obs, filt = self.observe(k, False)
            if self.every:
                if self.nav_on:
                    nx = self.nav.x
                    a = self.nav.imu - nx[:, 2]
                    tau = j * self.dt
                    pe, ve = nx[:, 0] + nx[:, 1] * tau + 0.5 * a * tau * tau, nx[:, 1] + a * tau
                else:
                    pe, ve = self.held_pv
                obs_p = dict(obs, pos=pe, vel=ve)
                if self.path_clock:
                    ref = self.advance_path(obs_p)
                self.position_step(obs_p, ref, self.dt)
            sp = self.att_tick(k, ref, obs, filt)
        if self.record:
            x = self.x
            r = self.rec
            r["pos"].append(x[0:3].T.copy())
            r["vel"].append(x[3:6].T.copy())
            r["euler"].append(self.eu.T.copy())
            r["rates"].append(x[10:13].T.copy())
            r["rotor"].append(x[13:17].T.copy())
            r["sp"].append(np.stack([np.broadcast_to(s, (self.B,)) for s in sp], axis=1))
            rp = self.ref_at(self.path_t)["pos"] if self.path_clock else ref["pos"]
            r["ref_pos"].append(np.broadcast_to(rp, (3, self.B)).T.copy())
            if self.nav_on:
                r["est_pos"].append(self.nav.x[:, 0].T.copy())

    def run(self, n_ticks: int | None = None):
        """Advance ``n_ticks`` attitude ticks (whole position periods; default: the flight)."""
        n = self.cfg.n_pos * self.ratio if n_ticks is None else n_ticks
        if n % self.ratio:
            raise ValueError(f"n_ticks = {n}: whole position periods of {self.ratio} ticks")
        kp0 = self.k // self.ratio
        for kp in range(kp0, kp0 + n // self.ratio):
            self.pos_tick(kp)
        self.k += n
        return self.x

    # ---------------------------------------------------------------- outputs
    def metrics(self) -> dict:
        """RolloutResult.metrics (means over the live ticks)."""
        m = self.m
        nt = np.maximum(m["ticks"], 1.0)
        return dict(att_mae_rad=(m["att_abs"] / nt).T, att_mse_rad2=(m["att_sq"] / nt).T,
                    pos_mae_m=(m["pos_abs"] / nt).T, pos_mse_m2=(m["pos_sq"] / nt).T,
                    sat_fraction=m["sat"] / nt, ticks=m["ticks"])

    def final_status(self):
        sat = self.metrics()["sat_fraction"]
        return np.where((self.status == 0) & (sat > self.cfg.max_sat_fraction), STATUS_SATURATED, self.status)

    def series(self) -> dict:
        """Recorded rows (B, T, ...) as RolloutResult.series with record_every = 1."""
        out = {k: np.stack(v, axis=1) for k, v in self.rec.items() if v}
        T = len(self.rec["pos"])
        out["t"] = (np.arange(T) + 1) * (self.dt * self.ratio)
        return out
