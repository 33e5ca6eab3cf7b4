"""Reference trajectories: waypoint legs (constant speed, acceleration-limited), holds, steps.

Build on the host with :class:`TrajectoryBuilder`; evaluate with ``Trajectory.at(t)`` (pure JAX,
jit/vmap friendly), which returns a :class:`sims.controllers.base.Reference`. Each leg starts
and ends at rest: trapezoidal speed profile (accelerate at ``accel``, cruise at ``speed``,
decelerate), or triangular when the leg is too short to reach ``speed``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import require
from sims.controllers.base import Reference
from sims.scurve_plan import square_waypoints as square_waypoints  # re-exported (no JAX)

_FIELDS = ("t0", "dur", "p0", "dirn", "length", "ta", "tc", "vp", "acc", "yaw", "euler", "use_att")


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Trajectory:
    """Piecewise segments (leading axis = segment). Times s, positions m, angles rad."""

    t0: jax.Array
    dur: jax.Array
    p0: jax.Array      # (S, 3)
    dirn: jax.Array    # (S, 3) unit direction of travel
    length: jax.Array
    ta: jax.Array      # acceleration phase duration
    tc: jax.Array      # cruise duration
    vp: jax.Array      # peak speed
    acc: jax.Array
    yaw: jax.Array
    euler: jax.Array   # (S, 3) attitude reference (attitude-step segments)
    use_att: jax.Array  # (S,) bool

    @property
    def duration(self) -> float:
        return float(np.asarray(self.t0)[-1] + np.asarray(self.dur)[-1])

    def at(self, t) -> Reference:
        t = jnp.asarray(t, self.t0.dtype)
        i = jnp.clip(jnp.searchsorted(self.t0, t, side="right") - 1, 0, self.t0.shape[0] - 1)
        g = lambda a: a[i]  # noqa: E731
        tau = jnp.clip(t - g(self.t0), 0.0, g(self.dur))
        ta, tc, vp, a, D = g(self.ta), g(self.tc), g(self.vp), g(self.acc), g(self.length)
        T = 2 * ta + tc
        td = T - tau
        s = jnp.where(tau < ta, 0.5 * a * tau ** 2,
                      jnp.where(tau < ta + tc, 0.5 * a * ta ** 2 + vp * (tau - ta),
                                jnp.where(tau < T, D - 0.5 * a * td ** 2, D)))
        sd = jnp.where(tau < ta, a * tau, jnp.where(tau < ta + tc, vp, jnp.where(tau < T, a * td, 0.0)))
        sdd = jnp.where(tau < ta, a, jnp.where(tau < ta + tc, 0.0, jnp.where(tau < T, -a, 0.0)))
        u = g(self.dirn)
        return Reference(pos=g(self.p0) + s * u, vel=sd * u, acc=sdd * u, yaw=g(self.yaw),
                         euler=g(self.euler), use_attitude_ref=g(self.use_att))


class TrajectoryBuilder:
    """Host-side builder: ``TrajectoryBuilder(start).move_to(p, speed, accel).hold(2.0).build()``."""

    def __init__(self, start=(0.0, 0.0, 0.0), yaw: float = 0.0):
        start = np.asarray(start, float)
        require(bool(start.shape == (3,) and np.all(np.isfinite(start))), "trajectory.start", start,
                "3 finite numbers (m)")
        self._pos = start
        self._yaw = float(yaw)
        self._t = 0.0
        self._segs: list[dict] = []

    def _add(self, dur, length=0.0, dirn=(1.0, 0.0, 0.0), ta=0.0, tc=0.0, vp=0.0, acc=0.0,
             euler=(0.0, 0.0, 0.0), use_att=False):
        self._segs.append(dict(t0=self._t, dur=dur, p0=self._pos.copy(), dirn=np.asarray(dirn, float),
                               length=length, ta=ta, tc=tc, vp=vp, acc=acc, yaw=self._yaw,
                               euler=np.asarray(euler, float), use_att=use_att))
        self._t += dur

    def hold(self, duration_s: float) -> "TrajectoryBuilder":
        """Hold the current position (and yaw) for ``duration_s``."""
        require(math.isfinite(duration_s) and duration_s > 0, "trajectory.hold", duration_s, "> 0 s")
        self._add(duration_s)
        return self

    def move_to(self, point, speed_m_s: float, accel_m_s2: float) -> "TrajectoryBuilder":
        """Straight leg to ``point`` at constant ``speed`` with acceleration limit ``accel``."""
        point = np.asarray(point, float)
        require(bool(point.shape == (3,) and np.all(np.isfinite(point))), "trajectory.waypoint", point,
                "3 finite numbers (m)")
        require(speed_m_s > 0 and math.isfinite(speed_m_s), "trajectory.speed_m_s", speed_m_s, "> 0")
        require(accel_m_s2 > 0 and math.isfinite(accel_m_s2), "trajectory.accel_m_s2", accel_m_s2, "> 0")
        delta = point - self._pos
        D = float(np.linalg.norm(delta))
        if D == 0.0:
            return self
        v, a = speed_m_s, accel_m_s2
        if D >= v * v / a:
            ta, tc, vp = v / a, (D - v * v / a) / v, v
        else:
            vp = math.sqrt(a * D)
            ta, tc = vp / a, 0.0
        self._add(2 * ta + tc, D, delta / D, ta, tc, vp, a)
        self._pos = point
        return self

    def waypoints(self, points, speed_m_s: float, accel_m_s2: float, hold_s: float = 0.0):
        for p in points:
            self.move_to(p, speed_m_s, accel_m_s2)
            if hold_s > 0:
                self.hold(hold_s)
        return self

    def step_to(self, point, duration_s: float) -> "TrajectoryBuilder":
        """Position step: jump the reference to ``point`` and hold it for ``duration_s``."""
        self._pos = np.asarray(point, float)
        return self.hold(duration_s)

    def attitude(self, roll: float, pitch: float, duration_s: float, yaw: float = 0.0):
        """Attitude reference (rad) for ``duration_s``; the position loop is bypassed meanwhile."""
        require(duration_s > 0, "trajectory.attitude.duration_s", duration_s, "> 0 s")
        for nm, v in (("roll", roll), ("pitch", pitch), ("yaw", yaw)):
            require(math.isfinite(v) and abs(v) < math.pi / 2, f"trajectory.attitude.{nm}", v,
                    "a finite angle in (-pi/2, pi/2) rad")
        self._add(duration_s, euler=(roll, pitch, yaw), use_att=True)
        return self

    def build(self, dtype=jnp.float32) -> Trajectory:
        require(len(self._segs) > 0, "trajectory", "empty", "at least one hold, leg or step")
        cols = {k: np.array([s[k] for s in self._segs]) for k in _FIELDS}
        out = {k: jnp.asarray(v, dtype if k != "use_att" else bool) for k, v in cols.items()}
        return Trajectory(**out)


def constant_reference(pos=(0.0, 0.0, 0.0), yaw=0.0, euler=None, dtype=jnp.float32):
    """Reference function of t: hold ``pos`` (or attitude ``euler`` if given, position loop off)."""
    pos = jnp.asarray(pos, dtype)
    eu = jnp.zeros(3, dtype) if euler is None else jnp.asarray(euler, dtype)

    def ref(t):
        z3 = jnp.zeros(3, dtype)
        return Reference(pos=pos, vel=z3, acc=z3, yaw=jnp.asarray(yaw, dtype), euler=eu,
                         use_attitude_ref=jnp.asarray(euler is not None))
    return ref
