"""qftjax: quantitative feedback theory (QFT) robust control design, accelerated by JAX.

The library for any SISO problem (no quadrotor inside): uncertain plants → templates → bounds →
loop shaping → classical verification → plots. Importing it changes no global state: frequency-
domain work needs JAX's 64-bit mode, which you switch on yourself (``qftjax.enable_x64()``, or
``jax.config.update("jax_enable_x64", True)``) before computing; the ``qftjax`` command does so.

Public API (``import qftjax``): the names in ``__all__``; sub-modules for the rest
(:mod:`qftjax.linear`, :mod:`qftjax.bounds`, :mod:`qftjax.verify`, :mod:`qftjax.fuzzy`, ...).
"""
from __future__ import annotations

from qftjax.errors import QFTInputError

__version__ = "0.1.0"


def enable_x64() -> None:
    """Switch JAX to 64-bit mode (needed by templates, bounds and verification)."""
    import jax

    jax.config.update("jax_enable_x64", True)


def require_x64(what: str) -> None:
    """Raise a clear error when 64-bit mode is off (frequency-domain work would lose precision)."""
    import jax

    # jax.config's options are attributes added at run time (Config.add_option): not in its types
    if not jax.config.jax_enable_x64:  # type: ignore[attr-defined]
        raise QFTInputError(what, "jax_enable_x64 = False",
                            "64-bit mode: call qftjax.enable_x64() (or "
                            "jax.config.update('jax_enable_x64', True)) before computing")


def __getattr__(name):
    # The curated API is imported lazily so `import qftjax` stays cheap and side-effect free.
    targets = {
        "TransferFunction": "qftjax.linear.tf", "tf": "qftjax.linear.tf", "zpk": "qftjax.linear.tf",
        "ParameterBox": "qftjax.uncertainty", "UncertainPlant": "qftjax.plants",
        "Spec": "qftjax.specs", "Weight": "qftjax.specs",
        "Template": "qftjax.templates", "compute_template": "qftjax.templates",
        "Bounds": "qftjax.bounds", "compute_bounds": "qftjax.bounds",
        "signed_distance_db": "qftjax.bounds",
        "verify": "qftjax.verify", "VerificationResult": "qftjax.verify",
        "load_config": "qftjax.config", "ProblemConfig": "qftjax.config",
    }
    if name in targets:
        import importlib
        return getattr(importlib.import_module(targets[name]), name)
    raise AttributeError(f"module 'qftjax' has no attribute {name!r}")


__all__ = ["QFTInputError", "enable_x64", "require_x64", "TransferFunction", "tf", "zpk",
           "ParameterBox", "UncertainPlant", "Spec", "Weight", "Template", "compute_template",
           "Bounds", "compute_bounds", "signed_distance_db", "verify", "VerificationResult",
           "load_config", "ProblemConfig"]
