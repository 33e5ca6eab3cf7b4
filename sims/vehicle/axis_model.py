"""The QFT plant set of one attitude axis, derived from the ``[vehicle]`` description.

Near hover, torque command (N·m) → angle (rad) of the roll or pitch axis is

    P(s) = 1 / (I·s²·(τ_m·s + 1)),   I = ixx (roll) or iyy (pitch), τ_m the motor lag (s),

(the first-order motor lag times the rigid-body double integrator; :mod:`sims.vehicle.linearise`
finds exactly this from the full model with ideal rotors). The parameter box takes each
quantity's nominal and range from the vehicle (a fixed value stays fixed), so the QFT templates
and the simulator sample the same vehicle.
"""
from __future__ import annotations

from qftjax.errors import QFTInputError
from qftjax.plants import UncertainPlant
from qftjax.uncertainty import ParameterBox

AXIS_INERTIA = {"pitch": "iyy", "roll": "ixx"}


def attitude_plant(vehicle, axis: str = "pitch") -> UncertainPlant:
    """UncertainPlant of ``axis`` ("pitch" or "roll") for a :class:`sims.vehicle.VehicleConfig`;
    parameters named after the vehicle's (``iyy``/``ixx``, ``tau_m``)."""
    if axis not in AXIS_INERTIA:
        raise QFTInputError("design.axis", axis, f"one of {sorted(AXIS_INERTIA)}")
    inertia = AXIS_INERTIA[axis]
    box = {}
    for name in (inertia, "tau_m"):
        nom, rng = vehicle.box[name]
        box[name] = nom if rng is None else {"nominal": nom, "range": list(rng)}
    return UncertainPlant.from_expressions(["1"], [f"{inertia}*tau_m", inertia, "0", "0"],
                                           ParameterBox.from_dict(box, "vehicle"), 0.0, 0.0,
                                           f"vehicle ({axis} axis)")
