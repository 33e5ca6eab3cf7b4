"""Batches of simulated flights for the joint tuning: which scenario windows, plants, winds and
noise keys are flown, and the per-sample time series the losses read.

A :class:`FlightSet` is one scenario case flown by ``P × W`` samples (plants × wind cases, drawn
from the study's ``[vehicle]`` and ``[wind]`` with a seed of the split it belongs to). The
scenario geometry (trajectory, disturbance, onset) comes from :func:`sims.scenarios.scenario_cases`, so
the tuner flies exactly the references the scenarios fly. Training windows share one length and
the free-flight mode, so every training case reuses one compiled gradient.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import jax
import numpy as np

from optimize.joint.config import CASES  # the flight cases (no JAX), re-exported
from optimize.joint.config import EVAL_CASES as EVAL_CASES
from sims import scenarios as sc
from sims.environment.wind import make_wind_cases
from sims.rollout import SimConfig, cross, reference_table, rollout


@dataclass(frozen=True)
class CaseGeometry:
    """Static description of one case: its SimConfig, reference table, disturbance, whether it
    has wind, and the disturbance onset (s; None without one)."""

    name: str
    cfg: SimConfig
    ref_tab: Any
    dist: Any
    windy: bool
    onset_s: float | None
    disturbed_axis: int          # 0 roll, 1 pitch (the hanging mass's axis)
    window: bool = False         # a training window: every window flies one SimConfig and batch shape
                                 # (calm cases with the turbulence filters on at zero intensity and
                                 # as many calm wind cases as the windy ones), so one compiled
                                 # gradient serves them all


def geometry(study, name: str, duration_s: float | None = None) -> CaseGeometry:
    """Case ``name`` of :data:`CASES`, cut to ``duration_s`` (None: the full case)."""
    scen, case = CASES[name]
    s = study.scenario(scen).to_dict()
    for c in sc.scenario_cases(scen, s):
        if c.name != case:
            continue
        d = c.duration_s if duration_s is None else duration_s
        d = math.ceil(d * study.sim.pos_rate_hz - 1e-9) / study.sim.pos_rate_hz
        window = duration_s is not None
        cfg = replace(study.sim, duration_s=d, mode=c.mode, record_every=1,
                      turbulence=study.sim.turbulence and (c.windy or window), workers=1)
        axis = 1 if int(getattr(c.disturbance, "rotor", 3)) in (1, 3) else 0
        return CaseGeometry(name, cfg, reference_table(c.trajectory, cfg), c.disturbance, c.windy,
                            c.events.get("onset"), axis, window)
    raise KeyError(name)


@dataclass(frozen=True)
class FlightSet:
    geo: CaseGeometry
    params: Any
    wind: Any
    key: Any
    seed: int

    @property
    def size(self) -> int:
        return self.params.batch_size


def draw(study, geo: CaseGeometry, n_plants: int, n_wind: int, seed: int) -> FlightSet:
    """``n_plants × n_wind`` samples of case ``geo`` from ``seed`` (plants, winds, noise)."""
    cfg = geo.cfg
    params = study.vehicle.sample_params(n_plants, seed=seed, method="uniform", dtype=cfg.jdtype)
    wc = study.wind if geo.windy else replace(study.wind, mean_speed_kmh=0.0, mean_speed_spread_kmh=0.0,
                                             turbulence="none", w20_m_s=None, sigma_m_s=None)
    wind = make_wind_cases(wc, n_wind if geo.windy or geo.window else 1, cfg.dt_att, seed=seed + 1,
                           dtype=cfg.jdtype)
    p, w = cross(params, wind)
    return FlightSet(geo, p, w, jax.random.key(seed), seed)


def sub_seed(base: int, *parts: int) -> int:
    """A 31-bit seed derived from a split's base seed and indices (step, case)."""
    return int(np.random.SeedSequence([int(base), *map(int, parts)]).generate_state(1)[0] & 0x7FFFFFFF)


def navigation_of(study):
    nav = getattr(study, "navigation", None)
    return nav if nav is not None and getattr(nav, "enabled", False) else None


def fly(stack, fs_params, fs_wind, ref_tab, dist, key, cfg: SimConfig, sensors, navigation=None):
    """The differentiable batched rollout of one flight set (inside jit/grad)."""
    kw = {} if navigation is None else {"navigation": navigation}
    return rollout(fs_params, fs_wind, stack, ref_tab, dist, cfg, key, sensors, **kw)
