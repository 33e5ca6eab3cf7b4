"""Where a flown plant-step's time goes: an ablation profile of the two stacks as
``sims/configs/paper.toml`` flies them, with XLA's own operation counts.

For each stack (``qft_fuzzy``, ``arducopter``) the forward rollout of
:mod:`experiments.benchmarks.sim_throughput`'s flown case (the square mission's window in wind,
float32, batch 4096) is compiled and timed as flown and with one part taken away at a time:

* ``substeps_1``: 1 RK4 step per 400 Hz tick instead of the config's substeps;
* ``no_navigation``: the position loop reads the true state plus white noise (no GPS/baro/IMU
  model, no Kalman filter);
* ``no_turbulence``: no Dryden turbulence (mean wind kept);
* ``no_sensor_noise``: no sensor noise draws (the counter-based Threefry normals of every tick);
* ``bare``: all four at once (1 substep, no navigation, no turbulence, no noise): the vehicle,
  wind, mixer and both controllers only.

The difference between a row's time per plant-step and the as-flown row's is what that part
costs. Each row also has XLA's cost analysis of the compiled program per sample
(``xla_*_per_sample``). XLA counts the body of a loop once, whatever its trip count (measured:
the per-sample count does not grow with the flight's length), so these are the operations of
one pass through each loop body (about one position tick with one attitude tick and one substep),
a size to compare between rows, not a per-step rate.

Every program is called on ``os.cpu_count()`` shards at once from threads, as
``sims.rollout.simulate`` runs it; compile time is reported apart. The machine may be shared:
load averages are recorded with every row.
"""
from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

NAME = "sim_profile"
BATCH, QUICK_BATCH = 4096, 256
WINDOW_S, QUICK_WINDOW_S = 0.5, 0.05
TARGET = 10e6                 # plant-steps/s (issue: the flown stacks at >= 10 M plant-steps/s)
VARIANTS = ("as_flown", "substeps_1", "no_navigation", "no_turbulence", "no_sensor_noise", "bare")


def _variant(name: str, cfg, nav):
    """(SimConfig, navigation) of a variant."""
    if name == "as_flown":
        return cfg, nav
    if name == "substeps_1":
        return replace(cfg, substeps=1), nav
    if name == "no_navigation":
        return cfg, None
    if name == "no_turbulence":
        return replace(cfg, turbulence=False), nav
    if name == "no_sensor_noise":
        return replace(cfg, sensor_noise=False), nav
    if name == "bare":
        return replace(cfg, substeps=1, turbulence=False, sensor_noise=False), None
    raise ValueError(f"variant {name!r}: one of {VARIANTS}")


def _cost(compiled) -> dict:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    ca = ca or {}
    return {"flops": float(ca.get("flops", float("nan"))),
            "bytes_accessed": float(ca.get("bytes accessed", float("nan"))),
            "transcendentals": float(ca.get("transcendentals", float("nan")))}


def profile_row(fc, stack: str, variant: str, B: int, repeats: int = 2) -> dict:
    """Compile and time one (stack, variant) at batch ``B`` (B/shards samples per shard)."""
    from optimize.joint import flights as fl
    from sims.environment.wind import WindFeatures
    from sims.rollout import reference_table, rollout
    geo, study = fc.geo, fc.study
    tree, make, _ = fc.stacks[stack]
    ctrl = make(tree)
    cfg, nav = _variant(variant, replace(geo.cfg, record_every=0, workers=0), fl.navigation_of(study))
    shards = max(1, min(os.cpu_count() or 1, B // 128))
    size = B // shards
    fs = fl.draw(study, geo, max(1, size // 2), 2, seed=0)      # one shard's samples
    tab = reference_table(fc.trajectory, cfg)
    feats = WindFeatures.of(fs.wind)
    kw = {} if nav is None else {"navigation": nav}

    def fly(params, wind, c, key, ids):
        r = rollout(params, wind, c, tab, geo.dist, cfg, key, study.sensors, sample_ids=ids,
                    wind_features=feats, **kw)
        return r.status, r.metrics

    t0 = time.perf_counter()
    args = (fs.params, fs.wind, ctrl, fs.key, jnp.arange(fs.size))
    compiled = jax.jit(fly).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    cost = _cost(compiled)

    def call():
        if shards == 1:
            jax.block_until_ready(compiled(*args))
            return
        with ThreadPoolExecutor(max_workers=shards) as pool:
            list(pool.map(lambda s: jax.block_until_ready(
                compiled(fs.params, fs.wind, ctrl, fs.key, jnp.arange(s * size, (s + 1) * size))),
                range(shards)))
    call()                                       # first call (allocation, thread start-up)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        call()
        best = min(best, time.perf_counter() - t)
    ticks = cfg.n_pos * cfg.ratio
    steps = shards * size * ticks
    per_sample = {k: v / size for k, v in cost.items()}     # one shard's program, loop bodies once
    return dict(stack=stack, variant=variant, batch=shards * size, shards=shards, substeps=cfg.substeps,
                navigation=nav is not None, turbulence=bool(cfg.turbulence), sensor_noise=bool(cfg.sensor_noise),
                ticks=ticks, run_s=best, compile_s=compile_s, plant_steps_per_s=steps / best,
                us_per_plant_step=1e6 * best / steps, xla_flops_per_sample=per_sample["flops"],
                xla_bytes_per_sample=per_sample["bytes_accessed"],
                xla_transcendentals_per_sample=per_sample["transcendentals"],
                load=[round(x, 2) for x in os.getloadavg()])


def run(quick: bool = False) -> dict:
    from experiments.benchmarks.sim_throughput import FLOWN_CASE, flown_case
    B = QUICK_BATCH if quick else BATCH
    window = QUICK_WINDOW_S if quick else WINDOW_S
    variants = ("as_flown", "bare") if quick else VARIANTS
    fc = flown_case(FLOWN_CASE, window)
    rows = []
    for st in ("qft_fuzzy", "arducopter"):
        for v in variants:
            rows.append(profile_row(fc, st, v, B, repeats=1 if quick else 3))
    parts = {}
    for st in ("qft_fuzzy", "arducopter"):
        base = next(r for r in rows if r["stack"] == st and r["variant"] == "as_flown")
        parts[st] = {r["variant"]: {"us_per_plant_step": r["us_per_plant_step"],
                                    "saved_us_per_plant_step": base["us_per_plant_step"] - r["us_per_plant_step"],
                                    "saved_fraction": 1 - r["us_per_plant_step"] / base["us_per_plant_step"],
                                    "speedup": base["us_per_plant_step"] / r["us_per_plant_step"]}
                     for r in rows if r["stack"] == st}
    res = {"name": NAME, "scenario": FLOWN_CASE, "window_s": window, "batch": B, "dtype": "float32",
           "cpu_count": os.cpu_count(), "target_plant_steps_per_s": TARGET, "rows": rows, "ablation": parts,
           "jax_version": jax.__version__,
           "cost_note": ("xla_*_per_sample: XLA's cost_analysis of one shard's compiled program divided by "
                         "the shard's batch; XLA counts each loop body once (not times its trip count), so "
                         "this is one pass through the tick loop's bodies: compare rows with each other"),
           "numpy_version": np.__version__}
    res["summary"] = "; ".join(
        f"{st}: as flown {parts[st]['as_flown']['us_per_plant_step']:.2f} us/plant-step"
        + "".join(f", {v} x{d['speedup']:.2f}" for v, d in parts[st].items() if v != "as_flown")
        for st in parts)
    return res
