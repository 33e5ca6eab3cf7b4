"""Linear systems: the transfer-function pytree, discretisation kernels, margins, time responses.

Public API: ``TransferFunction`` (``tf``, ``zpk``; ``.c2d`` / ``.d2c``), stability and margins
(``margins``, ``closed_loop_poles``, ``stable_by_poles``), time responses (``step_response``,
``discrete_step``, ``loop_step_response``) and the sampled-controller realisation
(``sampled_controller``). Sub-modules: :mod:`qftjax.linear.kernels` (polynomial, Tustin, ZOH and
expm kernels), :mod:`qftjax.linear.closed_loop`, :mod:`qftjax.linear.freqresp` (NumPy frequency
responses and loop algebra: ``freqresp_np``, ``series``, ``unity_feedback``, ``rational_loop``).
"""
from __future__ import annotations

from qftjax.lazy import lazy_exports

_TARGETS = {
    "TransferFunction": "qftjax.linear.tf", "tf": "qftjax.linear.tf", "zpk": "qftjax.linear.tf",
    "margins": "qftjax.linear.margins", "closed_loop_poles": "qftjax.linear.margins",
    "stable_by_poles": "qftjax.linear.margins",
    "step_response": "qftjax.linear.timeresp", "discrete_step": "qftjax.linear.timeresp",
    "loop_step_response": "qftjax.linear.timeresp",
    "sampled_controller": "qftjax.linear.realisation",
}



__all__ = ["TransferFunction", "tf", "zpk", "margins", "closed_loop_poles", "stable_by_poles",
           "step_response", "discrete_step", "loop_step_response", "sampled_controller"]

__getattr__, __dir__ = lazy_exports(__name__, _TARGETS, __all__)
