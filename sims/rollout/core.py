"""The pure, differentiable batched rollout (:func:`rollout`): the navigation schedule shared by
the batch, one sample's scan (:func:`single`) vmapped over plants x wind cases."""
from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp

from sims import navigation as navm
from sims.controllers.base import Reference
from sims.environment.disturbances import Disturbance
from sims.environment.wind import WindCases, WindFeatures
from sims.navigation import NavigationConfig
from sims.rng import key_words
from sims.rollout.results import STATUS_SATURATED, ControllerStack, RolloutResult
from sims.rollout.tick import SampleRun
from sims.sensors import SensorConfig
from sims.sim_config import SimConfig
from sims.vehicle.dynamics import PlantState, hover_state
from sims.vehicle.params import VehicleParams


def nav_schedule(navigation: NavigationConfig | None, cfg: SimConfig):
    """None without an enabled navigation config, else (model, fix kinds, (gains (n_pos, 3, 3, 3),
    fix index (n_pos,))): the estimator's covariance and gains depend on the model and the tick
    only (navigation.covariance_step), so they are run once for the batch, before the scan."""
    if navigation is None or not navigation.enabled:
        return None
    m = navigation.build(cfg.jdtype)
    kinds, idx = navm.fix_schedule(m, cfg.n_pos)
    return m, kinds, (navm.gain_schedule(m, cfg.n_pos, cfg.jdtype), jnp.asarray(idx))


def single(cfg: SimConfig, scfg: SensorConfig, p: VehicleParams, wc: WindCases,
            ctrl: ControllerStack, ref_tab: Reference, dist: Disturbance, key, x0: PlantState,
            nav=None, wind_features: WindFeatures | None = None):
    """Rollout of one plant/wind sample (vmapped by ``rollout``); ``nav``: None or the batch's
    navigation model and schedule (:func:`nav_schedule`); ``wind_features``: see :func:`rollout`.

    Noise: counter-based Threefry draws (:mod:`sims.rng`) from this sample's key; stream 0 =
    attitude and rate noise and stream 1 = Dryden inputs at every attitude tick k, stream 2 =
    position and velocity noise at every position tick (position and velocity are measured at the
    position rate: only the position controller reads them). With a navigation model the
    position controller reads the navigation estimate instead (stream 3 = GPS/baro/IMU draws at
    every position tick, the GPS ones only on GPS ticks; stream 4 = initial sensor biases) and
    stream 2 is not drawn.
    """
    model, fixes, sched = (None, (), None) if nav is None else nav
    run = SampleRun(cfg, scfg, p, wc, ctrl, dist, key_words(key),
                     (jnp.cos(wc.mean_dir), jnp.sin(wc.mean_dir)), model, nav_fixes=fixes,
                     wind_features=wind_features)
    if run.path_clock:
        run = replace(run, ref_tab=ref_tab)
    carry, rec = run.scan(run.init_carry(x0), ref_tab, sched)
    if rec is not None:
        rec = run.series(rec)
    metrics = carry.m.means()
    status = jnp.where((carry.status == 0) & (metrics["sat_fraction"] > cfg.max_sat_fraction),
                       STATUS_SATURATED, carry.status)
    return status, carry.fail_t, metrics, carry.x, rec


def rollout(params: VehicleParams, wind: WindCases, ctrl: ControllerStack, ref_tab: Reference,
            dist: Disturbance, cfg: SimConfig, key, sensors: SensorConfig = SensorConfig(),
            x0: PlantState | None = None, sample_ids=None, controller_batched: bool = False,
            navigation: NavigationConfig | None = None,
            wind_features: WindFeatures | None = None) -> RolloutResult:
    """Pure, differentiable batched rollout (no validation; call inside jit/grad).

    ``navigation`` (static; None or ``enabled = false``: the position loop reads true state plus
    the [sensors] white noise, as before): GPS/baro/IMU and the Kalman estimator of
    :mod:`sims.navigation` at the position rate feed both stacks' position loops.

    ``wind_features`` (static, :class:`sims.environment.wind.WindFeatures`): the optional wind
    terms (shear, gust, series) to trace; None: those ``wind`` has when its values are known here
    (outside jit), else all. A term left out must be zero in every case.

    ``ref_tab`` from :func:`reference_table`; ``key`` a PRNG key; sample ``i`` uses
    ``fold_in(key, sample_ids[i])`` so results do not depend on chunking. ``x0`` defaults to hover
    at the first reference position.
    """
    dtype = cfg.jdtype
    wind_features = WindFeatures.of(wind) if wind_features is None else wind_features
    params = params.astype(dtype)
    cast = lambda t: jax.tree_util.tree_map(  # noqa: E731
        lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, t)
    ctrl, dist, wind, ref_tab = cast(ctrl), cast(dist), cast(wind), cast(ref_tab)
    B = params.batch_size
    if x0 is None:
        pos0 = tuple(ref_tab.pos[0, i] for i in range(3))
        x0 = jax.vmap(lambda pp: hover_state(pp, pos=pos0, yaw=ref_tab.yaw[0], dtype=dtype))(params)
    ids = jnp.arange(B) if sample_ids is None else sample_ids
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(ids)
    nav = nav_schedule(navigation, cfg)      # shared by the batch: outside the vmap
    f = lambda p, w, c, k, x: single(cfg, sensors, p, w, c, ref_tab, dist, k, x, nav,  # noqa: E731
                                      wind_features)
    out = jax.vmap(f, in_axes=(0, 0, 0 if controller_batched else None, 0, 0))(
        params, wind, ctrl, keys, x0)
    return RolloutResult(*out)
