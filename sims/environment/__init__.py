"""The flight environment: wind (mean, shear, Dryden turbulence, gusts) and external disturbances.

Public API: ``WindConfig`` (the [wind] section) -> ``make_wind_cases`` -> ``WindCases`` (a batch
of wind realisations; ``wind_at`` evaluates one), and ``Disturbance`` (external forces/torques,
e.g. ``hanging_mass``).
"""
from __future__ import annotations

from qftjax.lazy import lazy_exports

_TARGETS = {
    "WindConfig": "sims.environment.wind", "WindCases": "sims.environment.wind",
    "make_wind_cases": "sims.environment.wind", "wind_at": "sims.environment.wind",
    "dryden_psd": "sims.environment.wind",
    "Disturbance": "sims.environment.disturbances",
    "hanging_mass": "sims.environment.disturbances",
}



__all__ = ["WindConfig", "WindCases", "make_wind_cases", "wind_at", "dryden_psd", "Disturbance",
           "hanging_mass"]

__getattr__, __dir__ = lazy_exports(__name__, _TARGETS, __all__)
