"""Linear systems: the transfer-function pytree, discretisation kernels, margins, time responses.

Public API: ``TransferFunction`` (``tf``, ``zpk``; ``.c2d`` / ``.d2c``), stability and margins
(``margins``, ``closed_loop_poles``, ``stable_by_poles``), time responses (``step_response``,
``discrete_step``, ``loop_step_response``) and the sampled-controller realisation
(``sampled_controller``). Sub-modules: :mod:`qftjax.linear.kernels` (polynomial, Tustin, ZOH and
expm kernels), :mod:`qftjax.linear.closed_loop`.
"""
from __future__ import annotations

_TARGETS = {
    "TransferFunction": "qftjax.linear.tf", "tf": "qftjax.linear.tf", "zpk": "qftjax.linear.tf",
    "margins": "qftjax.linear.margins", "closed_loop_poles": "qftjax.linear.margins",
    "stable_by_poles": "qftjax.linear.margins",
    "step_response": "qftjax.linear.timeresp", "discrete_step": "qftjax.linear.timeresp",
    "loop_step_response": "qftjax.linear.timeresp",
    "sampled_controller": "qftjax.linear.realisation",
}


def __getattr__(name):
    # imported lazily so importing the package stays cheap and side-effect free
    if name in _TARGETS:
        import importlib
        return getattr(importlib.import_module(_TARGETS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))


__all__ = ["TransferFunction", "tf", "zpk", "margins", "closed_loop_poles", "stable_by_poles",
           "step_response", "discrete_step", "loop_step_response", "sampled_controller"]
