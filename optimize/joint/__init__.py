"""Joint robust tuning through the simulator: fuzzy position breakpoints and universes with the
QFT attitude controller and prefilter, under the QFT bounds, judged on held-out flights.

``tune_study(study, out_dir, progress=True, resume=False)`` runs ``[tuning]`` of a study and
writes ``tuning.json``, ``tuned.toml`` and plots to ``out_dir``; modules: :mod:`.config`
(``[tuning]``), :mod:`.params` (θ ↔ controllers ↔ config values), :mod:`.flights` (batches),
:mod:`.loss` (losses, aggregation, exact metrics), :mod:`.qft` (bounds constraint, verifier),
:mod:`.train` (optimiser, validation, checkpoints), :mod:`.report` (TOML, plots).
"""
from __future__ import annotations

from qftjax.lazy import lazy_exports

__all__ = ["tune_study"]

# lazy: ``optimize.joint.config`` (parsing ``[tuning]``) must not load the tuner and JAX
__getattr__, __dir__ = lazy_exports(__name__, {"tune_study": "optimize.joint.run"}, __all__)
