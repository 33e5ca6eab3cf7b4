"""Hand-vectorised NumPy reference of the simulator's model and PID cascade (benchmark baseline).

Same equations as sims.vehicle.dynamics (component form, arrays of shape (B,)), the same
mixer, RK4 substeps, Dryden filters (taken from a WindCases), sensor noise and 20 Hz filter, and
the same PIDPosition / PIDAttitude laws as sims.controllers.simple_pid. Free flight, no
external disturbance.
"""
from __future__ import annotations

import numpy as np

from sims.sensors import lowpass2p_coeffs, lowpass2p_step

G = 9.80665


class NumpySim:
    def __init__(self, p, wind, pos_ctrl, att_ctrl, sensors, att_rate=400.0, pos_rate=100.0,
                 substeps=4, dtype=np.float32, noise=True, turbulence=True):
        f = lambda a: np.asarray(a, dtype)  # noqa: E731
        self.p = {k: f(getattr(p, k)) for k in ("mass", "ixx", "iyy", "izz", "arm", "b", "d",
                                                "tau_m", "drag_lin_xy", "drag_lin_z",
                                                "drag_quad_xy", "drag_quad_z", "omega_min",
                                                "omega_max")}
        assert p.frame == "+"
        self.w = {k: f(getattr(wind, k)) for k in ("mean_speed", "mean_dir", "ad_u", "ld_u", "ad_v",
                                                   "ld_v", "c_v", "ad_w", "ld_w", "c_w", "x0")}
        self.pc = {k: float(getattr(pos_ctrl, k)) for k in pos_ctrl.__dataclass_fields__}
        self.ac = {k: float(getattr(att_ctrl, k)) for k in att_ctrl.__dataclass_fields__}
        self.sig = np.asarray(sensors.sigmas(), dtype)
        self.noise, self.turb = noise and sensors.noisy, turbulence
        self.dt = 1.0 / att_rate
        self.ratio = int(round(att_rate / pos_rate))
        self.sub = substeps
        self.alpha = sensors.lowpass_alpha(self.dt)
        self.gyro_c = lowpass2p_coeffs(att_rate, sensors.gyro_filter_hz)   # the IMU's gyro filter
        self.dtype = dtype
        B = self.p["mass"].shape[0]
        om = np.sqrt(self.p["mass"] * G / (4 * self.p["b"]))
        z = np.zeros(B, dtype)
        # state rows: pos 0-2, vel 3-5, quat 6-9, omega 10-12, rotor 13-16
        self.x = np.stack([z, z, z + 5, z, z, z, z + 1, z, z, z, z, z, z, om, om, om, om]).astype(dtype)
        self.dry = self.w["x0"].T.copy()
        self.filt = np.zeros((3, B), dtype)
        self.gyro_d = (np.zeros((3, B), dtype), np.zeros((3, B), dtype))     # from rest (hover)
        self.pos_i = np.zeros((3, B), dtype)
        self.att_i = np.zeros((2, B), dtype)
        self.sp = (z, z, z, self.pc["mass"] * G + z)
        self.rng = np.random.default_rng(0)

    def deriv(self, x, cmd, wind):
        p = self.p
        px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, o1, o2, o3, o4 = x
        R00 = 1 - 2 * (qy * qy + qz * qz); R01 = 2 * (qx * qy - qw * qz); R02 = 2 * (qx * qz + qw * qy)  # noqa: E702
        R10 = 2 * (qx * qy + qw * qz); R11 = 1 - 2 * (qx * qx + qz * qz); R12 = 2 * (qy * qz - qw * qx)  # noqa: E702
        R20 = 2 * (qx * qz - qw * qy); R21 = 2 * (qy * qz + qw * qx); R22 = 1 - 2 * (qx * qx + qy * qy)  # noqa: E702
        f1, f2, f3, f4 = p["b"] * o1 * o1, p["b"] * o2 * o2, p["b"] * o3 * o3, p["b"] * o4 * o4
        T = f1 + f2 + f3 + f4
        tx = p["arm"] * (f4 - f2)
        ty = p["arm"] * (f3 - f1)
        tz = -p["d"] * (o1 * o1 - o2 * o2 + o3 * o3 - o4 * o4)
        rx, ry, rz = vx - wind[0], vy - wind[1], vz - wind[2]
        bx = R00 * rx + R10 * ry + R20 * rz
        by = R01 * rx + R11 * ry + R21 * rz
        bz = R02 * rx + R12 * ry + R22 * rz
        fbx = -(p["drag_lin_xy"] * bx + p["drag_quad_xy"] * np.abs(bx) * bx)
        fby = -(p["drag_lin_xy"] * by + p["drag_quad_xy"] * np.abs(by) * by)
        fbz = -(p["drag_lin_z"] * bz + p["drag_quad_z"] * np.abs(bz) * bz) + T
        m = p["mass"]
        ax = (R00 * fbx + R01 * fby + R02 * fbz) / m
        ay = (R10 * fbx + R11 * fby + R12 * fbz) / m
        az = (R20 * fbx + R21 * fby + R22 * fbz) / m - G
        Ix, Iy, Iz = p["ixx"], p["iyy"], p["izz"]
        dwx = (tx - (wy * Iz * wz - wz * Iy * wy)) / Ix
        dwy = (ty - (wz * Ix * wx - wx * Iz * wz)) / Iy
        dwz = (tz - (wx * Iy * wy - wy * Ix * wx)) / Iz
        dq = (-0.5 * (qx * wx + qy * wy + qz * wz), 0.5 * (qw * wx + qy * wz - qz * wy),
              0.5 * (qw * wy - qx * wz + qz * wx), 0.5 * (qw * wz + qx * wy - qy * wx))
        it = 1 / p["tau_m"]
        return np.stack([vx, vy, vz, ax, ay, az, *dq, dwx, dwy, dwz, (cmd[0] - o1) * it,
                         (cmd[1] - o2) * it, (cmd[2] - o3) * it, (cmd[3] - o4) * it])

    @staticmethod
    def euler(x):
        qw, qx, qy, qz = x[6], x[7], x[8], x[9]
        return (np.arctan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy)),
                np.arcsin(np.clip(2 * (qw * qy - qz * qx), -1, 1)),
                np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)))

    def pos_step(self, pos, vel, eu, ref_pos):
        c = self.pc
        e = ref_pos[:, None] - pos
        ev = -vel
        self.pos_i = np.clip(self.pos_i + e * self.dt * self.ratio, -c["i_limit"], c["i_limit"])
        kp = np.array([c["kp_xy"], c["kp_xy"], c["kp_z"]], self.dtype)[:, None]
        kd = np.array([c["kd_xy"], c["kd_xy"], c["kd_z"]], self.dtype)[:, None]
        ki = np.array([c["ki_xy"], c["ki_xy"], c["ki_z"]], self.dtype)[:, None]
        a = kp * e + kd * ev + ki * self.pos_i
        cy, sy = np.cos(eu[2]), np.sin(eu[2])
        ml = c["max_lean"]
        pitch = np.clip((a[0] * cy + a[1] * sy) / G, -ml, ml)
        roll = np.clip((a[0] * sy - a[1] * cy) / G, -ml, ml)
        tilt = np.maximum(np.cos(eu[0]) * np.cos(eu[1]), 0.5)
        thrust = c["mass"] * (G + a[2]) / tilt
        yr = c["k_yaw"] * np.arctan2(np.sin(-eu[2]), np.cos(-eu[2]))
        self.sp = (roll, pitch, yr, thrust)

    def att_step(self, eu, rates):
        c = self.ac
        roll, pitch, yr, thrust = self.sp
        e = np.stack([roll - eu[0], pitch - eu[1]])
        self.att_i = np.clip(self.att_i + e * self.dt, -c["i_limit"], c["i_limit"])
        u = c["kp"] * e - c["kd"] * rates[:2] + c["ki"] * self.att_i
        tau = (c["ixx"] * u[0], c["iyy"] * u[1], c["izz"] * c["kr_yaw"] * (yr - rates[2]))
        # "+" mixer
        p = self.p
        k = p["d"] / p["b"]
        f = (thrust / 4 - tau[1] / (2 * p["arm"]) - tau[2] / (4 * k),
             thrust / 4 - tau[0] / (2 * p["arm"]) + tau[2] / (4 * k),
             thrust / 4 + tau[1] / (2 * p["arm"]) - tau[2] / (4 * k),
             thrust / 4 + tau[0] / (2 * p["arm"]) + tau[2] / (4 * k))
        return [np.sqrt(np.clip(fi / p["b"], p["omega_min"] ** 2, p["omega_max"] ** 2)) for fi in f]

    def wind(self):
        w = self.w
        cs, sn = np.cos(w["mean_dir"]), np.sin(w["mean_dir"])
        wx, wy, wz = w["mean_speed"] * cs, w["mean_speed"] * sn, 0 * cs
        if self.turb:
            d = self.dry
            tu, tv, tw = d[0], w["c_v"][:, 0] * d[1] + w["c_v"][:, 1] * d[2], \
                w["c_w"][:, 0] * d[3] + w["c_w"][:, 1] * d[4]
            wx, wy, wz = wx + tu * cs - tv * sn, wy + tu * sn + tv * cs, wz + tw
        return wx, wy, wz

    def tick(self, k, ref_pos):
        B = self.x.shape[1]
        pos_tick = k % self.ratio == 0
        # as the JAX rollout: position/velocity noise is drawn at the position rate only; one
        # generator call per tick (rows: euler 3, rates 3, Dryden 5, then pos 3, vel 3)
        rows = (6 if self.noise else 0) + (5 if self.turb else 0) + (6 if self.noise and pos_tick else 0)
        r = self.rng.standard_normal((rows, B), dtype=np.float32).astype(self.dtype, copy=False) \
            if rows else None
        i_dry = 6 if self.noise else 0
        r_att = r[0:6] if self.noise else None
        r_pv = r[rows - 6:] if self.noise and pos_tick else None
        x = self.x
        if self.turb:
            w, d, n = self.w, self.dry, r[i_dry:i_dry + 5]
            u = w["ad_u"] * d[0] + w["ld_u"] * n[0]
            v = [w["ad_v"][:, i, 0] * d[1] + w["ad_v"][:, i, 1] * d[2] + w["ld_v"][:, i, 0] * n[1]
                 + w["ld_v"][:, i, 1] * n[2] for i in range(2)]
            ww = [w["ad_w"][:, i, 0] * d[3] + w["ad_w"][:, i, 1] * d[4] + w["ld_w"][:, i, 0] * n[3]
                  + w["ld_w"][:, i, 1] * n[4] for i in range(2)]
            self.dry = np.stack([u, *v, *ww])
        eu = np.stack(self.euler(x))
        pos, vel, rates = x[0:3], x[3:6], x[10:13]
        if self.noise:
            s = self.sig[:, None]
            eu, rates = eu + s[0:3] * r_att[0:3], rates + s[3:6] * r_att[3:6]
            if pos_tick:
                pos, vel = pos + s[6:9] * r_pv[0:3], vel + s[9:12] * r_pv[3:6]
        de = eu - self.filt
        de[2] = np.arctan2(np.sin(de[2]), np.cos(de[2]))
        self.filt = self.filt + self.alpha * de
        rates, self.gyro_d = lowpass2p_step(rates, self.gyro_d, self.gyro_c)
        if pos_tick:
            self.pos_step(pos, vel, eu, ref_pos)
        cmd = self.att_step(eu, rates)
        wind = self.wind()
        x = self.integrate(x, cmd, wind)
        x[6:10] /= np.sqrt(np.sum(x[6:10] ** 2, axis=0))
        self.x = x

    def run(self, n_ticks, ref_pos=(0.0, 0.0, 5.0)):
        ref = np.asarray(ref_pos, self.dtype)
        for k in range(n_ticks):
            self.tick(k, ref)
        return self.x

    def integrate(self, x, cmd, wind):
        """RK4 substeps with inputs held over the tick."""
        h = self.dt / self.sub
        for _ in range(self.sub):
            k1 = self.deriv(x, cmd, wind)
            k2 = self.deriv(x + h / 2 * k1, cmd, wind)
            k3 = self.deriv(x + h / 2 * k2, cmd, wind)
            k4 = self.deriv(x + h * k3, cmd, wind)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x


class IvpSim(NumpySim):
    """One plant (B = 1) integrated tick by tick with scipy's solve_ivp (RK45) instead of RK4."""

    def __init__(self, *a, rtol=1e-8, atol=1e-10, **kw):
        super().__init__(*a, dtype=np.float64, **kw)
        self.rtol, self.atol = rtol, atol

    def integrate(self, x, cmd, wind):
        from scipy.integrate import solve_ivp
        sol = solve_ivp(lambda t, y: self.deriv(y[:, None], cmd, wind)[:, 0], (0.0, self.dt),
                        x[:, 0], method="RK45", rtol=self.rtol, atol=self.atol)
        return sol.y[:, -1:].copy()
