"""The ``[attitude]`` section (:class:`AttitudeConfig`), parsed and validated without JAX; the
flown QFT attitude controller is :mod:`sims.controllers.qft_attitude` (which re-exports it)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sims.controllers.ac_pid import PIDGains

_MOVED_TO_LOOP = {"filter_hz": "[loop] derivative_filter_hz", "filter_mode": "[loop] filter_mode",
                  "prewarp_rad_s": "[loop] prewarp_rad_s (omit it for plain Tustin)"}


@dataclass(frozen=True)
class AttitudeConfig:
    """``[attitude]``: output limits (N·m; None = the vehicle's full-command torques), integrator
    clamp (N·m; None = half the roll/pitch limit), the yaw-rate AC_PID (normalised units) and the
    yaw torque at a unit command (N·m; None = the frame's full-yaw torque). The loop itself (rate,
    derivative filter, mode, prewarp) is ``[loop]``."""

    torque_max_nm: tuple | None = None
    integrator_max_nm: float | None = None
    # the yaw-rate AC_PID defaults (the one definition; from_design's yaw=None uses them too)
    yaw_rate_p: float = 0.18
    yaw_rate_i: float = 0.018
    yaw_rate_d: float = 0.0
    yaw_rate_imax: float = 0.5
    yaw_rate_fltt_hz: float = 20.0
    yaw_rate_flte_hz: float = 2.5
    yaw_rate_fltd_hz: float = 0.0
    yaw_torque_nm: float | None = None

    @classmethod
    def from_dict(cls, d: dict | None) -> "AttitudeConfig":
        from qftjax.config.schema import check_keys, number, number_list
        d = check_keys({} if d is None else d, cls.__dataclass_fields__, "attitude", moved=_MOVED_TO_LOOP)
        kw: dict[str, Any] = {}
        for k, v in d.items():
            f = f"attitude.{k}"
            if k == "torque_max_nm":
                kw[k] = number_list(v, f, length=3, lo=0.0, lo_open=True, unit="N·m")
            elif k in ("integrator_max_nm", "yaw_torque_nm"):
                kw[k] = number(v, f, lo=0.0, lo_open=True, unit="N·m")
            else:
                kw[k] = number(v, f, lo=0.0)
        return cls(**kw)

    def yaw_gains(self) -> PIDGains:
        """The yaw-rate AC_PID gains of this section."""
        from sims.controllers.ac_pid import PIDGains
        return PIDGains.make(self.yaw_rate_p, self.yaw_rate_i, self.yaw_rate_d, self.yaw_rate_imax,
                             self.yaw_rate_fltt_hz, self.yaw_rate_flte_hz, self.yaw_rate_fltd_hz)

    def with_torque_limits(self, torque_max_nm) -> "AttitudeConfig":
        """Copy with ``torque_max_nm`` filled in when the config left it out."""
        if self.torque_max_nm is not None:
            return self
        from dataclasses import replace
        return replace(self, torque_max_nm=tuple(float(t) for t in torque_max_nm))


__all__ = ["AttitudeConfig"]
