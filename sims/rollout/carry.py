"""The scan carry of one sample (pytrees): plant, sensor, navigation and controller states,
status and the running metric sums; :func:`select` freezes a state at a failure."""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from sims.controllers.base import AttitudeSetpoint, pytree
from sims.navigation import NavState
from sims.vehicle.dynamics import PlantState


def select(ok, new, old):
    """``new`` where ``ok`` else ``old``, leaf by leaf (a sample's state frozen at its failure)."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)


@pytree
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


@pytree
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


@pytree
class ImuCarry:
    """IMU filter states (ArduPilot LowPassFilter2p delay elements) and the true velocity of the
    previous attitude tick (the accelerometer senses its backward difference)."""

    gyro: tuple             # (d1, d2), each (3,) rad/s
    acc: tuple              # (d1, d2), each (3,) m/s²
    vel_prev: tuple         # (3,) m/s


@pytree
class NavCarry:
    """Navigation model state and the true velocity of the previous position tick (the true
    acceleration fed to the IMU model is its backward difference over one position period)."""

    s: NavState
    vel_prev: tuple         # (3,) m/s


@pytree
class Health:
    """Status of a new plant state: failure code and the tracking errors the metrics use."""

    code: jax.Array         # () STATUS_* of this state (0 = fine)
    eu: tuple               # (3,) Euler angles, rad
    pos_err: tuple          # (3,) pos - ref, m
