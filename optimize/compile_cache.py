"""Opt-in persistent JAX compilation cache for the tuner (``--compile-cache DIR`` on
``qftjax design``/``qftjax sweep``, or the environment variable ``QFTJAX_COMPILE_CACHE``).

Compiling the tuner's solver, worst-case search and prefilter fit is most of a cold run's time;
with the cache, a second *process* on the same problem shapes reuses the compiled executables.
Off by default: the targets are stated for a cold process without it.
"""
from __future__ import annotations

import os

ENV = "QFTJAX_COMPILE_CACHE"


def enable(path: str | None = None) -> str | None:
    """Enable the cache at ``path`` (or ``$QFTJAX_COMPILE_CACHE``); returns the directory used or None."""
    path = path or os.environ.get(ENV)
    if not path:
        return None
    import jax
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return str(path)
