"""The flight environment: wind (mean, shear, Dryden turbulence, gusts) and external disturbances.

Public API: ``WindConfig`` (the [wind] section) -> ``make_wind_cases`` -> ``WindCases`` (a batch
of wind realisations; ``wind_at`` evaluates one), and ``Disturbance`` (external forces/torques,
e.g. ``hanging_mass``).
"""
from __future__ import annotations

_TARGETS = {
    "WindConfig": "sims.environment.wind", "WindCases": "sims.environment.wind",
    "make_wind_cases": "sims.environment.wind", "wind_at": "sims.environment.wind",
    "dryden_psd": "sims.environment.wind",
    "Disturbance": "sims.environment.disturbances",
    "hanging_mass": "sims.environment.disturbances",
}


def __getattr__(name):
    # imported lazily so importing the package stays cheap and side-effect free
    if name in _TARGETS:
        import importlib
        return getattr(importlib.import_module(_TARGETS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))


__all__ = ["WindConfig", "WindCases", "make_wind_cases", "wind_at", "dryden_psd", "Disturbance",
           "hanging_mass"]
