"""Nonlinear quadrotor model: parameters, rigid-body dynamics, mixer, hover linearisation.

Public API: vehicle parameters (``VehicleParams`` pytree, ``VehicleConfig`` section,
``make_params``), the rigid-body state and its integration over a control tick (``PlantState``,
``integrate_tick`` of :mod:`sims.vehicle.integrators`, ``derivative``, ...) and the motor mixer
(``mix``); :mod:`sims.vehicle.linearise` for the hover linearisation.
"""
from __future__ import annotations

from qftjax.lazy import lazy_exports

_TARGETS = {
    "GRAVITY": "sims.vehicle.params", "RECON_VEHICLE": "sims.vehicle.params",
    "VehicleConfig": "sims.vehicle.params", "VehicleParams": "sims.vehicle.params",
    "make_params": "sims.vehicle.params", "validate_params": "sims.vehicle.params",
    "Env": "sims.vehicle.dynamics", "PlantState": "sims.vehicle.dynamics",
    "derivative": "sims.vehicle.dynamics", "euler_from_quat": "sims.vehicle.dynamics",
    "hover_state": "sims.vehicle.dynamics", "integrate_tick": "sims.vehicle.integrators",
    "quat_from_euler": "sims.vehicle.dynamics", "rk4_step": "sims.vehicle.dynamics",
    "state_to_vec": "sims.vehicle.dynamics", "vec_to_state": "sims.vehicle.dynamics",
    "mix": "sims.vehicle.mixer", "mix_unclipped": "sims.vehicle.mixer",
    "wrench": "sims.vehicle.mixer",
}



__all__ = ["GRAVITY", "RECON_VEHICLE", "VehicleConfig", "VehicleParams", "make_params",
           "validate_params", "Env", "PlantState", "derivative", "euler_from_quat", "hover_state",
           "integrate_tick", "quat_from_euler", "rk4_step", "state_to_vec", "vec_to_state", "mix",
           "mix_unclipped", "wrench"]

__getattr__, __dir__ = lazy_exports(__name__, _TARGETS, __all__)
