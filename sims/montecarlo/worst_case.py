"""Adversarial worst-case search through the differentiable simulator (reported beside the
certificate, never mixed into it): gradient ascent from several starts over the vehicle box on a
smooth peak of the hanging-mass attitude error on the gimbal."""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax


def hanging_mass_worst_case(study, n_starts: int = 8, n_steps: int = 10, seed: int = 0,
                            learning_rate: float = 0.3, sharpness: float = 200.0) -> dict:
    """Maximise the smooth peak (1/k)·logsumexp(k·|error|) of the disturbed-axis attitude error
    over the uncertain vehicle parameters (box coordinates through a sigmoid, so every iterate is
    inside the box). Returns the worst case found: parameters, peak (deg, exact max), history."""
    from sims.rollout import reference_table, rollout
    from sims.scenarios import build_stacks, scenario_cases
    from sims.vehicle.params import make_params, with_values
    s = study.scenario("disturbance")
    case = next(c for c in scenario_cases("disturbance", s) if c.name == "gimbal")
    dist = case.disturbance
    cfg = replace(study.sim,
                  duration_s=math.ceil(case.duration_s * study.sim.pos_rate_hz - 1e-9) / study.sim.pos_rate_hz,
                  mode=case.mode, record_every=1, turbulence=False, sensor_noise=False, remat_tick=True)
    stack = build_stacks(study)[0]["qft_fuzzy"]
    nom = study.vehicle.nominal_dict()
    names = [k for k, (_, rng) in study.vehicle.box.items()
             if rng is not None and rng[1] > rng[0] and not (study.vehicle.tie_roll_pitch and k == "ixx")]
    lo = jnp.asarray([study.vehicle.box[k][1][0] for k in names])
    hi = jnp.asarray([study.vehicle.box[k][1][1] for k in names])
    from sims.environment.wind import make_wind_cases
    calm = make_wind_cases(replace(study.wind, mean_speed_kmh=0.0, mean_speed_spread_kmh=0.0, turbulence="none",
                                   w20_m_s=None, sigma_m_s=None), 1, cfg.dt_att, seed=0, dtype=cfg.jdtype)
    tab = reference_table(case.trajectory, cfg)
    ax = 1 if s["rotor"] in (1, 3) else 0
    onset = case.events["onset"]
    tie = study.vehicle.tie_roll_pitch

    base = make_params({k: np.full(1, v) for k, v in nom.items()}, frame=study.vehicle.frame,
                       dtype=cfg.jdtype)

    def params_of(u):
        vals = (lo + (hi - lo) * jax.nn.sigmoid(u)).astype(cfg.jdtype)
        d = {k: vals[i][None] for i, k in enumerate(names)}
        if tie and "iyy" in d:
            d["ixx"] = d["iyy"]
        return with_values(base, **d)

    def peaks(u):
        r = rollout(params_of(u), calm, stack, tab, dist, cfg, jax.random.key(seed), study.sensors)
        t = r.series["t"][0]
        err = jnp.abs(r.series["euler"][0, :, ax] - r.series["sp"][0, :, ax])
        err = jnp.where(t >= onset, err, 0.0)
        return jax.nn.logsumexp(sharpness * err) / sharpness, jnp.max(err)

    vg = jax.jit(jax.value_and_grad(lambda u: peaks(u)[0]))
    exact = jax.jit(lambda u: peaks(u)[1])
    rng = np.random.default_rng(seed)
    opt = optax.adam(learning_rate)
    best: dict[str, Any] | None = None
    history: list[dict[str, Any]] = []
    for k in range(n_starts):
        u = jnp.asarray(rng.normal(0.0, 1.5, len(names)))
        st = opt.init(u)
        for _ in range(n_steps):
            v, g = vg(u)
            upd, st = opt.update(-g, st)
            u = optax.apply_updates(u, upd)
        pk = float(np.degrees(exact(u)))
        vals = np.asarray(lo + (hi - lo) * jax.nn.sigmoid(u))
        history.append(dict(start=k, peak_deg=pk, parameters=dict(zip(names, vals.tolist()))))
        if best is None or pk > best["peak_deg"]:
            best = history[-1]
    return dict(objective="hanging-mass peak attitude error on the gimbal (deg), maximised over the "
                          "vehicle box by Adam from random starts (smooth max during the ascent, exact max "
                          "reported)", n_starts=n_starts, n_steps=n_steps, worst=best, starts=history,
                note="a worst case found by search, not a probability: never part of the certificate")
