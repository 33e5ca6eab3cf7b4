"""sims: the batched multi-rate quadrotor flight simulator (JAX), built on :mod:`qftjax`.

Public API (``import sims``): the closed-loop rollout (``simulate``, ``simulate_chunked``,
``rollout`` for gradients, ``SimConfig``, ``ControllerStack``, ``RolloutResult`` and its status
helpers), references (``TrajectoryBuilder``) and sensors (``SensorConfig``). Sub-packages:
:mod:`sims.vehicle` (plant), :mod:`sims.environment` (wind, disturbances),
:mod:`sims.controllers` (controller interface and the controllers); :mod:`sims.scenarios` runs the
named test flights.
"""
from __future__ import annotations

from qftjax.lazy import lazy_exports

_TARGETS = {
    "ControllerStack": "sims.rollout", "SimConfig": "sims.rollout",
    "RolloutResult": "sims.rollout", "simulate": "sims.rollout",
    "simulate_chunked": "sims.rollout", "rollout": "sims.rollout", "cross": "sims.rollout",
    "reference_table": "sims.rollout", "check_inputs": "sims.rollout",
    "status_counts": "sims.rollout", "masked_mean": "sims.rollout", "STATUS_OK": "sims.rollout",
    "STATUS_ATTITUDE": "sims.rollout", "STATUS_POSITION": "sims.rollout",
    "STATUS_NONFINITE": "sims.rollout", "STATUS_SATURATED": "sims.rollout",
    "STATUS_NAMES": "sims.rollout",
    "Trajectory": "sims.trajectory", "TrajectoryBuilder": "sims.trajectory",
    "constant_reference": "sims.trajectory", "square_waypoints": "sims.trajectory",
    "SensorConfig": "sims.sensors",
}



__all__ = ["ControllerStack", "SimConfig", "RolloutResult", "simulate", "simulate_chunked",
           "rollout", "cross", "reference_table", "check_inputs", "status_counts", "masked_mean",
           "STATUS_OK", "STATUS_ATTITUDE", "STATUS_POSITION", "STATUS_NONFINITE",
           "STATUS_SATURATED", "STATUS_NAMES", "Trajectory", "TrajectoryBuilder",
           "constant_reference", "square_waypoints", "SensorConfig"]

__getattr__, __dir__ = lazy_exports(__name__, _TARGETS, __all__)
