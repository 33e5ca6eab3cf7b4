"""Closed-loop simulator throughput and gradient cost (issue: vectorised quadrotor simulator).

One plant-step = one 400 Hz control tick with its RK4 substeps, Dryden wind, sensor noise and the
PID cascade. Compares the jitted JAX rollout (float32) with a hand-vectorised NumPy
implementation of the same model and controller, and with a per-plant solve_ivp loop, all
measured in this run; then times one gradient of a rollout loss against the forward run.
"""
from __future__ import annotations

import os
import resource
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchmarks.numpy_quadrotor import IvpSim, NumpySim
from sims.controllers.simple_pid import PIDAttitude, PIDPosition
from sims.environment.disturbances import Disturbance
from sims.vehicle import VehicleConfig
from sims.vehicle.dynamics import state_to_vec
from sims.rollout import ControllerStack, SimConfig, reference_table, rollout, simulate
from sims.sensors import SensorConfig
from sims.trajectory import constant_reference
from sims.environment.wind import WindConfig, make_wind_cases

NAME = "sim_throughput"
REF = constant_reference((0.0, 0.0, 5.0))
CTRL = ControllerStack(PIDPosition(), PIDAttitude())


def _setup(B, cfg, seed=0, dtype=jnp.float32):
    p = VehicleConfig().sample_params(B, seed=seed, dtype=dtype)
    w = make_wind_cases(WindConfig(), B, cfg.dt_att, seed=seed, dtype=dtype)
    return p, w


def _time(fn, repeats=2):
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def _jax_throughput(B, cfg, workers):
    """One ``simulate`` call on B samples split into ``workers`` concurrent shards (1 = one call)."""
    cfg = replace(cfg, workers=workers)
    p, w = _setup(B, cfg)
    t0 = time.perf_counter()
    r = simulate(p, w, CTRL, REF, cfg=cfg, key=jax.random.key(0))
    jax.block_until_ready(r)
    compile_s = time.perf_counter() - t0
    run_s = _time(lambda: simulate(p, w, CTRL, REF, cfg=cfg, key=jax.random.key(1)))
    steps = B * cfg.n_pos * cfg.ratio
    return dict(batch=B, workers=workers, ticks=cfg.n_pos * cfg.ratio, first_call_s=compile_s,
                run_s=run_s, plant_steps_per_s=steps / run_s,
                n_ok=int(np.sum(np.asarray(r.status) == 0)))


def _physics_only(B, cfg, n_ticks=200):
    """The plant alone (RK4 substeps, held rotor commands, no wind/controller): the ceiling."""
    from sims.vehicle import Env, hover_state, integrate_tick
    p, _ = _setup(B, cfg)
    x0 = jax.vmap(lambda q: hover_state(q, dtype=jnp.float32))(p)
    env = Env.zero(jnp.float32)

    @jax.jit
    def run_(p, x):
        def body(x, _):
            return jax.vmap(lambda q, s: integrate_tick(q, s, s.rotor, env, cfg.dt_att, cfg.substeps,
                                                        unroll=cfg.unroll))(p, x), None
        return jax.lax.scan(body, x, None, length=n_ticks)[0]
    jax.block_until_ready(run_(p, x0))
    dt = _time(lambda: run_(p, x0))
    return dict(batch=B, ticks=n_ticks, run_s=dt, plant_steps_per_s=B * n_ticks / dt)


def _numpy_throughput(B, n_ticks, cfg, workers=1):
    """The NumPy reference on B samples, split into ``workers`` halves run on threads (NumPy
    releases the GIL inside its array operations), so the comparison with sharded JAX is fair."""
    p, w = _setup(B, cfg)
    size = -(-B // workers)
    sims = [NumpySim(p.index(slice(s, s + size)), w.index(slice(s, s + size)), CTRL.position,
                     CTRL.attitude, SensorConfig(), substeps=cfg.substeps) for s in range(0, B, size)]
    for sim in sims:
        sim.run(2)
    t = time.perf_counter()
    if workers == 1:
        sims[0].run(n_ticks)
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(lambda sim: sim.run(n_ticks), sims))
    dt = time.perf_counter() - t
    return dict(batch=B, workers=workers, ticks=n_ticks, run_s=dt, plant_steps_per_s=B * n_ticks / dt)


def _agreement(cfg):
    """JAX rollout vs the NumPy reference, float64, no noise/turbulence: max |state difference|."""
    c = replace(cfg, dtype="float64", sensor_noise=False, turbulence=False, duration_s=0.25)
    p, w = _setup(8, c, dtype=jnp.float64)
    r = simulate(p, w, CTRL, REF, cfg=c)
    sim = NumpySim(p, w, CTRL.position, CTRL.attitude, SensorConfig(), substeps=c.substeps,
                   dtype=np.float64, noise=False, turbulence=False)
    xn = sim.run(c.n_pos * c.ratio)
    xj = np.asarray(state_to_vec(r.final_state)).T
    return float(np.max(np.abs(xn - xj)))


def _ivp_throughput(n_plants, n_ticks, cfg):
    p, w = _setup(n_plants, cfg, dtype=jnp.float64)
    t = time.perf_counter()
    for i in range(n_plants):
        sim = IvpSim(p.index(slice(i, i + 1)), w.index(slice(i, i + 1)), CTRL.position,
                     CTRL.attitude, SensorConfig(), substeps=cfg.substeps)
        sim.run(n_ticks)
    dt = time.perf_counter() - t
    return dict(plants=n_plants, ticks=n_ticks, run_s=dt, plant_steps_per_s=n_plants * n_ticks / dt,
                method="RK45 rtol 1e-8 per 400 Hz tick")


def _gradient(B, duration_s, segment_s, cfg):
    c = replace(cfg, duration_s=duration_s, remat_segment_s=segment_s, record_every=0)
    p, w = _setup(B, c)
    tab = reference_table(REF, c)

    def loss(ctrl):
        r = rollout(p, w, ctrl, tab, Disturbance(), c, jax.random.key(0))
        ok = (r.status == 0).astype(jnp.float32)
        return jnp.sum(ok * (jnp.sum(r.metrics["pos_mse_m2"], -1) + jnp.sum(r.metrics["att_mse_rad2"], -1))
                       ) / jnp.maximum(jnp.sum(ok), 1.0)
    f = jax.jit(loss)
    g = jax.jit(jax.grad(loss))
    out = {}
    for name, fn in (("forward", f), ("gradient", g)):
        t = time.perf_counter()
        comp = fn.lower(CTRL).compile()
        out[f"{name}_compile_s"] = time.perf_counter() - t
        mem = comp.memory_analysis()
        if mem is not None:
            out[f"{name}_peak_bytes"] = int(mem.temp_size_in_bytes + mem.argument_size_in_bytes
                                            + mem.output_size_in_bytes)
        out[f"{name}_s"] = _time(lambda: comp(CTRL))
    grads = comp(CTRL)
    leaves = jax.tree_util.tree_leaves(grads)
    out.update(batch=B, duration_s=duration_s, remat_segment_s=segment_s,
               grad_finite=bool(all(np.all(np.isfinite(np.asarray(x))) for x in leaves)),
               ratio_gradient_over_forward=out["gradient_s"] / out["forward_s"],
               process_max_rss_bytes=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
    return out


def run(quick: bool = False) -> dict:
    t_start = time.perf_counter()
    cfg = SimConfig(duration_s=0.25 if quick else 1.0)   # rolled loops (unroll=True is slower here)
    batches = [1024] if quick else [1024, 4096, 16384]
    cores = os.cpu_count() or 1
    jx1 = [_jax_throughput(B, cfg, 1) for B in batches]
    jxn = [_jax_throughput(B, cfg, cores) for B in batches] if cores > 1 else jx1
    phys = _physics_only(batches[-1], cfg)
    n_ticks = 10 if quick else 40
    npy1 = [_numpy_throughput(B, n_ticks, cfg, 1) for B in batches]
    npyn = [_numpy_throughput(B, n_ticks, cfg, cores) for B in batches] if cores > 1 else npy1
    ivp = _ivp_throughput(2 if quick else 16, 5 if quick else 40, cfg)
    # quick mode skips the two extra compilations (agreement check, gradient): on the shared
    # 2-core CPU the gradient's compile alone can exceed the quick budget
    agree = None if quick else _agreement(replace(cfg, unroll=False))
    # remat per position tick (SimConfig.remat_tick, the default), one segment
    grad = None if quick else _gradient(1024, 10.0, 0.0, replace(cfg, unroll=False))
    best = max(r["plant_steps_per_s"] for r in jx1 + jxn)
    ratio = lambda js, ns: [j["plant_steps_per_s"] / n["plant_steps_per_s"] for j, n in zip(js, ns)]  # noqa: E731
    # each side at its best (NumPy on threads can be slower than on one: its GIL-free parts are short)
    best_of = lambda a, b: [x if x["plant_steps_per_s"] >= y["plant_steps_per_s"] else y  # noqa: E731
                            for x, y in zip(a, b)]
    r_single, r_cores = ratio(jx1, npy1), ratio(best_of(jx1, jxn), best_of(npy1, npyn))
    return dict(
        name=NAME, quick=quick, dtype="float32", cpu_count=cores,
        load_average=list(os.getloadavg()), jax_version=jax.__version__,
        config=dict(att_rate_hz=cfg.att_rate_hz, pos_rate_hz=cfg.pos_rate_hz, substeps=cfg.substeps,
                    wind="mean 15+-5 km/h + light Dryden", sensors="noise + 20 Hz filter",
                    controller="PID cascade (sims.controllers.simple_pid)", unroll=cfg.unroll),
        jax_one_call=jx1, jax_sharded=jxn, jax_physics_only=phys,
        numpy_reference=npy1, numpy_reference_threads=npyn, solve_ivp_loop=ivp,
        numpy_vs_jax_max_abs_state_diff_float64=agree,
        ratio_jax_over_numpy_one_thread=r_single,
        ratio_jax_over_numpy_each_at_best=r_cores,
        ratio_jax_over_solve_ivp=best / ivp["plant_steps_per_s"],
        gradient=grad,
        targets=dict(plant_steps_per_s_10M=best >= 1e7, vs_numpy_5x=min(r_cores) >= 5.0,
                     gradient_le_5x_forward=None if grad is None else
                     grad["ratio_gradient_over_forward"] <= 5.0,
                     gradient_peak_under_4GiB=None if grad is None else
                     grad.get("gradient_peak_bytes", 0) < 4 * 2 ** 30),
        wall_s=time.perf_counter() - t_start,
    )


if __name__ == "__main__":
    import json
    import sys
    print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
