"""What a rollout returns and what it is given: the status codes, :class:`ControllerStack`,
:class:`RolloutResult`, batching every plant with every wind case (:func:`cross`) and the
per-sample summaries (:func:`status_counts`, :func:`masked_mean`)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sims.environment.wind import WindCases
from sims.vehicle.dynamics import PlantState
from sims.vehicle.params import VehicleParams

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


def status_counts(status) -> dict:
    s = np.asarray(status)
    return {name: int(np.sum(s == code)) for code, name in STATUS_NAMES.items()}


def masked_mean(values, status):
    """Mean over samples with status ok (NaN-free by construction); returns (mean, n_ok)."""
    ok = np.asarray(status) == STATUS_OK
    v = np.asarray(values)
    n = int(ok.sum())
    return (v[ok].mean(axis=0) if n else np.full(v.shape[1:], np.nan)), n
