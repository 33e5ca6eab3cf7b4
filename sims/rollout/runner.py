"""Running rollouts from the host: input checks, one compiled program per static configuration,
shards of the batch on a thread pool (one per core), and chunks for any number of samples."""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import require
from sims.environment.disturbances import Disturbance
from sims.environment.wind import WindCases, WindFeatures
from sims.navigation import NavigationConfig
from sims.rollout.core import rollout
from sims.rollout.reference import reference_table
from sims.rollout.results import ControllerStack, RolloutResult
from sims.sensors import SensorConfig
from sims.sim_config import SimConfig
from sims.vehicle.params import VehicleParams, validate_params


def check_inputs(params: VehicleParams, wind: WindCases, cfg: SimConfig, dist: Disturbance,
                 navigation: NavigationConfig | None = None):
    """Host-side validation before any simulation (raises QFTInputError)."""
    cfg.validate()
    if navigation is not None:
        navigation.validate()
        require(not navigation.enabled or abs(navigation.rate_hz - cfg.pos_rate_hz) < 1e-9,
                "navigation.rate_hz", navigation.rate_hz,
                f"the position-loop rate sim.pos_rate_hz = {cfg.pos_rate_hz:g} Hz")
    validate_params(params)
    require(params.batch_size is not None, "params", "unbatched", "a leading batch axis (use make_params "
            "with arrays, or jax.tree_util.tree_map(lambda a: a[None], p))")
    require(wind.size == params.batch_size, "wind", wind.size,
            f"the same batch size as params ({params.batch_size}); use cross(params, wind)")
    for k, v in vars(wind).items():
        require(bool(np.all(np.isfinite(np.asarray(v)))), f"wind.{k}", "non-finite", "finite values")
    dist.validate()


_JIT_CACHE: dict = {}
MIN_SHARD = 128     # batches smaller than 2 x this run as one call


def n_workers(cfg: SimConfig) -> int:
    """Concurrent shards: ``cfg.workers``, or one per CPU core when 0."""
    return cfg.workers or os.cpu_count() or 1


def nav_key(navigation):
    return navigation if navigation is not None and navigation.enabled else None


def jitted(cfg: SimConfig, sensors: SensorConfig, controller_batched: bool, navigation=None,
            wind_features: WindFeatures = WindFeatures()):
    """One compiled rollout per static configuration (``workers`` does not change the program);
    ``wind_features``: the wind terms traced (:meth:`WindFeatures.of` the batch)."""
    navigation = nav_key(navigation)
    key = (replace(cfg, workers=0), sensors, controller_batched, navigation, wind_features)
    fn = _JIT_CACHE.get(key)
    if fn is None:
        fn = jax.jit(lambda p, w, c, r, d, k, ids: rollout(p, w, c, r, d, cfg, k, sensors, None, ids,
                                                           controller_batched, navigation,
                                                           wind_features))
        _JIT_CACHE[key] = fn
    return fn


def run_shards(fn, params, wind, ctrl, tab, dist, key, controller_batched, starts, size, B,
                workers, to_numpy, progress=None):
    """Run ``fn`` on equal-size shards [s, s + size) (the last one padded by repeating the final
    sample, so there is one compilation), ``workers`` at a time on a thread pool: XLA releases the
    GIL, so shards run on separate cores. Samples are independent (per-sample keys), so the result
    does not depend on the sharding."""
    def one(s):
        idx = np.minimum(np.arange(s, s + size), B - 1)
        take = lambda t: jax.tree_util.tree_map(lambda a: a[idx], t)  # noqa: E731
        r = fn(take(params), take(wind), take(ctrl) if controller_batched else ctrl, tab, dist, key,
               jnp.asarray(idx))
        n = min(size, B - s)
        return jax.tree_util.tree_map(lambda a: (np.asarray(a) if to_numpy else a)[:n], r)
    pool = ThreadPoolExecutor(max_workers=workers) if workers > 1 and len(starts) > 1 else None
    parts = []
    try:
        for s, r in zip(starts, pool.map(one, starts) if pool else map(one, starts)):
            parts.append(r)
            if progress is not None:
                progress(min(s + size, B), B)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    if len(parts) == 1:
        return parts[0]
    cat = np.concatenate if to_numpy else jnp.concatenate
    return jax.tree_util.tree_map(lambda *a: cat(a), *parts)


def simulate(params: VehicleParams, wind: WindCases, ctrl: ControllerStack, reference,
             dist: Disturbance | None = None, cfg: SimConfig = SimConfig(), key=None,
             sensors: SensorConfig = SensorConfig(), controller_batched: bool = False,
             navigation: NavigationConfig | None = None) -> RolloutResult:
    """Validate, then run the batched rollout (see module docstring), split into one shard per
    worker (``cfg.workers``) run concurrently; returns JAX arrays. ``navigation``: see
    :func:`rollout`."""
    dist = Disturbance() if dist is None else dist
    check_inputs(params, wind, cfg, dist, navigation)
    key = jax.random.key(0) if key is None else key
    tab = reference_table(reference, cfg)
    fn = jitted(cfg, sensors, controller_batched, navigation, WindFeatures.of(wind))
    B = params.batch_size
    assert B is not None       # check_inputs requires a leading batch axis
    n = max(1, min(n_workers(cfg), B // MIN_SHARD))
    if n == 1:
        return fn(params, wind, ctrl, tab, dist, key, jnp.arange(B))
    size = -(-B // n)
    return run_shards(fn, params, wind, ctrl, tab, dist, key, controller_batched,
                       list(range(0, B, size)), size, B, n, to_numpy=False)


def simulate_chunked(params: VehicleParams, wind: WindCases, ctrl: ControllerStack, reference,
                     dist: Disturbance | None = None, cfg: SimConfig = SimConfig(), key=None,
                     sensors: SensorConfig = SensorConfig(), progress=None,
                     navigation: NavigationConfig | None = None) -> RolloutResult:
    """Run B samples in chunks of ``cfg.chunk_size`` (last chunk padded, one compilation), up to
    ``cfg.workers`` chunks at a time, returning numpy results; memory is bounded by the chunk size
    times the number of workers. Time series are not kept (record_every = 0). ``progress(done,
    total)`` is called in order as chunks finish."""
    dist = Disturbance() if dist is None else dist
    cfg = replace(cfg, record_every=0)
    check_inputs(params, wind, cfg, dist, navigation)
    key = jax.random.key(0) if key is None else key
    tab = reference_table(reference, cfg)
    B = params.batch_size
    assert B is not None       # check_inputs requires a leading batch axis
    C = min(cfg.chunk_size, B)
    fn = jitted(cfg, sensors, False, navigation, WindFeatures.of(wind))
    return run_shards(fn, params, wind, ctrl, tab, dist, key, False, list(range(0, B, C)), C, B,
                       n_workers(cfg), to_numpy=True, progress=progress)
