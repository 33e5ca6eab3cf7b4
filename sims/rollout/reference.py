"""The reference on the attitude-tick grid: :func:`reference_table` evaluates a trajectory once
per rollout, :func:`reference_at` reads it at a fractional tick (the path clock)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from sims.controllers.base import Reference
from sims.sim_config import SimConfig


def reference_table(reference, cfg: SimConfig) -> Reference:
    """Evaluate a reference function of t (or an object with ``.at``) on the attitude-tick grid."""
    fn = reference.at if hasattr(reference, "at") else reference
    n = cfg.n_pos * cfg.ratio
    t = jnp.arange(n, dtype=cfg.jdtype) * jnp.asarray(cfg.dt_att, cfg.jdtype)
    tab = jax.vmap(fn)(t)
    return jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, cfg.jdtype if jnp.issubdtype(a.dtype, jnp.floating) else a.dtype),
        tab)


def reference_at(tab: Reference, tau) -> Reference:
    """The reference table read at a fractional row ``tau`` (attitude ticks; clipped to the
    table): linear between rows for floats, the lower row for flags. Exact at integer ``tau``."""
    n = tab.pos.shape[0]
    tau = jnp.clip(tau, 0, n - 1)
    i0 = jnp.floor(tau).astype(jnp.int32)
    i1 = jnp.minimum(i0 + 1, n - 1)
    w = tau - i0.astype(tau.dtype)

    def row(a):
        if jnp.issubdtype(a.dtype, jnp.floating):
            return a[i0] + w.astype(a.dtype) * (a[i1] - a[i0])
        return a[i0]
    return jax.tree_util.tree_map(row, tab)
