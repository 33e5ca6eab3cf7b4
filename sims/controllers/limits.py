"""Actuator authority of a vehicle, shared by every controller stack.

Both stacks (QFT and the ArduCopter baseline) clip torques at the same limits, so a comparison is
fair. The model is ArduPilot's: rotor thrust linear in throttle (MOT_THST_EXPO ignored), full
throttle = every rotor at ``omega_max``, so per-rotor maximum thrust ``f_max = b·omega_max²`` and
the (learned, MOT_HOVER_LEARN) hover throttle ``thr_hover = m·g/(4·f_max)``. ArduPilot normalises
the roll/pitch/yaw motor factors to ±0.5, so for the "+" frame a full roll command (1.0) raises one
side rotor by ``f_max/2`` and lowers the opposite one by ``f_max/2``: torque ``arm·f_max``. A full yaw
command changes all four rotors by ``f_max/2`` with alternating sign: ``2·(d/b)·f_max``. For the "x"
frame all four rotors act on roll/pitch with lever ``arm/√2``: ``√2·arm·f_max``.
"""
from __future__ import annotations

import math

from qftjax.errors import QFTInputError

GRAVITY_MSS = 9.80665

# [RECON] vehicle of sims/configs/reconstruction.md (as sims.vehicle.params.RECON_VEHICLE
# nominal values).
RECON = dict(mass=1.5, arm=0.25, b=1.4e-5, d=2.35e-7, omega_max=838.0, frame="+")


def authority(mass=RECON["mass"], arm=RECON["arm"], b=RECON["b"], d=RECON["d"],
              omega_max=RECON["omega_max"], frame: str = "+") -> dict:
    """Per-rotor max thrust (N), hover throttle, and torques (N·m) at a full normalised command."""
    f_max = b * omega_max ** 2
    if frame == "+":
        rp = arm * f_max
    elif frame == "x":
        rp = math.sqrt(2.0) * arm * f_max
    else:
        raise QFTInputError("frame", frame, "one of '+', 'x'")
    return dict(f_max_n=f_max, thr_hover=mass * GRAVITY_MSS / (4.0 * f_max),
                thrust_max_n=4.0 * f_max, torque_max_nm=(rp, rp, 2.0 * (d / b) * f_max))


def max_torques_nm(**vehicle) -> tuple[float, float, float]:
    """Torques (N·m) at a full normalised roll, pitch, yaw command (ArduPilot motor-mix units)."""
    return authority(**vehicle)["torque_max_nm"]
