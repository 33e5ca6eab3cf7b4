"""The shipped study presets (``*.toml`` here, then the QFT textbook problems of
``qftjax.configs``); light (no JAX), so ``qftjax config list/show`` need not load the parser."""
from __future__ import annotations

from qftjax.config.files import shipped_configs

STUDY_PRESETS = ("sims.configs", "qftjax.configs")   # quadrotor studies, then QFT textbook problems


def shipped_studies() -> list[str]:
    return shipped_configs(STUDY_PRESETS)
