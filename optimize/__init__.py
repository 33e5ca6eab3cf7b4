"""optimize: automatic QFT loop shaping (the tuner) on top of :mod:`qftjax`.

Public API: ``tune`` / ``tune_config`` with ``TuneOptions`` -> ``TuneResult``; controller and
prefilter parameterisations (``Structure``, ``PAPER_CONTROLLER``, ``DEFAULT_PREFILTER``); the
batched constrained solver (``make_solver``, ``SolverOptions``, ``SolverStats``); starting points
(``classical_seeds``); realised controllers (``controller_tf``, ``prefilter_tf``) and export
(``export_json``, ``export_c_header``, ``discrete_parts``).
"""
from __future__ import annotations

from qftjax.lazy import lazy_exports

_TARGETS = {
    "tune": "optimize.qft_tuner", "tune_config": "optimize.qft_tuner",
    "TuneOptions": "optimize.qft_tuner", "TuneResult": "optimize.qft_tuner",
    "Structure": "optimize.structures", "PAPER_CONTROLLER": "optimize.structures",
    "DEFAULT_PREFILTER": "optimize.structures",
    "make_solver": "optimize.solver", "SolverOptions": "optimize.solver",
    "SolverStats": "optimize.solver",
    "classical_seeds": "optimize.seeding",
    "controller_tf": "optimize.loop",
    "prefilter_tf": "optimize.prefilter",
    "export_json": "optimize.export", "export_c_header": "optimize.export",
    "discrete_parts": "optimize.export",
}



__all__ = ["tune", "tune_config", "TuneOptions", "TuneResult", "Structure", "PAPER_CONTROLLER",
           "DEFAULT_PREFILTER", "make_solver", "SolverOptions", "SolverStats", "classical_seeds",
           "controller_tf", "prefilter_tf", "export_json", "export_c_header", "discrete_parts"]

__getattr__, __dir__ = lazy_exports(__name__, _TARGETS, __all__)
