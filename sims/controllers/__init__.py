"""Controllers for the simulator: the shared interface and every controller with its state type.

Interface (:mod:`sims.controllers.base`): ``Observation``, ``Reference``, ``AttitudeSetpoint`` and
the ``PositionController`` / ``AttitudeController`` protocols (``init() -> state``,
``step(state, obs, ref_or_setpoint, dt) -> (output, state)``; every state is a frozen dataclass
pytree). Controllers: the QFT attitude controller, the fuzzy position controller, ArduCopter's
attitude and position controllers (their parameters: ``ArduCopterParams``), a simple PID cascade,
and ArduPilot's ``AC_PID``.
"""
from __future__ import annotations

from qftjax.lazy import lazy_exports

_TARGETS = {
    "Observation": "sims.controllers.base", "Reference": "sims.controllers.base",
    "AttitudeSetpoint": "sims.controllers.base", "PositionController": "sims.controllers.base",
    "AttitudeController": "sims.controllers.base",
    "QFTAttitudeController": "sims.controllers.qft_attitude",
    "QFTAttitudeState": "sims.controllers.qft_attitude",
    "FuzzyPositionController": "sims.controllers.fuzzy_position",
    "FuzzyPositionState": "sims.controllers.fuzzy_position",
    "FuzzyPositionConfig": "sims.controllers.fuzzy_position",
    "FuzzyAxisConfig": "sims.controllers.fuzzy_position",
    "ArduAttitudeController": "sims.controllers.arducopter",
    "ArduAttitudeState": "sims.controllers.arducopter",
    "ArduPositionController": "sims.controllers.arducopter",
    "ArduPositionState": "sims.controllers.arducopter",
    "ArduCopterParams": "sims.controllers.ardu_params",
    "PIDPosition": "sims.controllers.simple_pid",
    "PIDPositionState": "sims.controllers.simple_pid",
    "PIDAttitude": "sims.controllers.simple_pid",
    "PIDAttitudeState": "sims.controllers.simple_pid",
    "PIDGains": "sims.controllers.ac_pid", "PIDState": "sims.controllers.ac_pid",
    "pid_init": "sims.controllers.ac_pid", "pid_step": "sims.controllers.ac_pid",
}



__all__ = ["Observation", "Reference", "AttitudeSetpoint", "PositionController",
           "AttitudeController", "QFTAttitudeController", "QFTAttitudeState",
           "FuzzyPositionController", "FuzzyPositionState", "FuzzyPositionConfig",
           "FuzzyAxisConfig", "ArduAttitudeController", "ArduAttitudeState",
           "ArduPositionController", "ArduPositionState", "ArduCopterParams", "PIDPosition",
           "PIDPositionState", "PIDAttitude", "PIDAttitudeState", "PIDGains", "PIDState", "pid_init",
           "pid_step"]

__getattr__, __dir__ = lazy_exports(__name__, _TARGETS, __all__)
