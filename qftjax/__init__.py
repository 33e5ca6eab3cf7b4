"""qftjax: quantitative feedback theory (QFT) robust control design, accelerated by JAX."""
from __future__ import annotations

import jax

# Frequency-domain work (templates, bounds, verification) needs float64; the simulator
# chooses float32 explicitly where speed matters.
jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"
