"""Actuator authority of the reconstructed vehicle, shared by every controller stack.

Both stacks (QFT and the ArduCopter baseline) clip torques at the same limits, so a comparison is
fair. The model is ArduPilot's: rotor thrust linear in throttle (MOT_THST_EXPO ignored), hover at
throttle ``thr_hover`` (MOT_THST_HOVER, default 0.35), hence per-rotor maximum thrust
``f_max = m·g / (4·thr_hover)``. For the "+" frame a full roll command raises one side rotor by
``f_max/2`` and lowers the opposite one by ``f_max/2`` (ArduPilot normalises roll/pitch/yaw
factors to ±0.5), so the roll/pitch torque at command 1 is ``arm·f_max``; a full yaw command
changes all four rotors by ``f_max/2`` with alternating sign, giving ``2·(d/b)·f_max``.
For the "x" frame the roll/pitch arms are ``arm/√2`` per rotor with all four rotors acting:
``4·(f_max/2)·arm/√2 = √2·arm·f_max``.
"""
from __future__ import annotations

import math

GRAVITY_MSS = 9.80665

# [RECON] vehicle of NOTES.md: 1.5 kg, arm 0.25 m, b = 1.4e-5 N·s², d = 2.35e-7 N·m·s².
RECON_MASS_KG = 1.5
RECON_ARM_M = 0.25
RECON_YAW_MOMENT_ARM_M = 2.35e-7 / 1.4e-5       # d/b, m
ARDUCOPTER_THR_HOVER = 0.35                     # MOT_THST_HOVER default


def rotor_max_thrust_n(mass_kg=RECON_MASS_KG, thr_hover=ARDUCOPTER_THR_HOVER) -> float:
    """Per-rotor maximum thrust (N) implied by the hover throttle."""
    return mass_kg * GRAVITY_MSS / (4.0 * thr_hover)


def max_torques_nm(mass_kg=RECON_MASS_KG, arm_m=RECON_ARM_M, yaw_arm_m=RECON_YAW_MOMENT_ARM_M,
                   thr_hover=ARDUCOPTER_THR_HOVER, frame: str = "+") -> tuple[float, float, float]:
    """Torques (N·m) at a full normalised roll, pitch, yaw command (ArduPilot motor-mix units)."""
    f_max = rotor_max_thrust_n(mass_kg, thr_hover)
    if frame == "+":
        rp = arm_m * f_max
    elif frame == "x":
        rp = math.sqrt(2.0) * arm_m * f_max
    else:
        from qftjax.errors import QFTInputError
        raise QFTInputError("frame", frame, "one of '+', 'x'")
    return (rp, rp, 2.0 * yaw_arm_m * f_max)


def max_collective_thrust_n(mass_kg=RECON_MASS_KG, thr_hover=ARDUCOPTER_THR_HOVER) -> float:
    """Collective thrust (N) at full throttle."""
    return 4.0 * rotor_max_thrust_n(mass_kg, thr_hover)
