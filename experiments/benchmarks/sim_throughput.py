"""Closed-loop simulator throughput and gradient cost (issue: vectorised quadrotor simulator).

One plant-step = one 400 Hz control tick of one plant with its RK4 substeps, Dryden wind, sensor
noise and the controllers. Compares the jitted JAX rollout (float32) with a hand-vectorised NumPy
implementation of the same model and controller, and with a per-plant solve_ivp loop, all
measured in this run; then times one gradient of a rollout loss against the forward run.

Two parts:

* ``simple_pid`` (the keys ``jax_one_call`` ... ``gradient``, summarised in ``simple_pid``): the
  PID cascade of sims.controllers.simple_pid without navigation, against
  :mod:`experiments.benchmarks.numpy_quadrotor`;
* ``flown``: the two stacks as ``sims/configs/paper.toml`` flies them (:func:`flown_rows`): the
  square mission's window in wind (mean wind, Dryden turbulence), sensors, the navigation filter,
  at batch 256 / 1024 / 4096 / 16384, forward (``sims.rollout.simulate``, one shard per core as
  the scenarios' Monte Carlo runs it) and gradient (the joint-tuning loss of
  ``optimize.joint.train``), against :mod:`experiments.benchmarks.numpy_flown` (the same model
  in NumPy: tests/test_bench_numpy_flown.py checks the trajectories agree), compile time apart.
"""
from __future__ import annotations

import os
import resource
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchmarks.numpy_flown import FlownNumpySim
from experiments.benchmarks.numpy_quadrotor import IvpSim, NumpySim
from sims.controllers.simple_pid import PIDAttitude, PIDPosition
from sims.environment.disturbances import Disturbance
from sims.environment.wind import WindConfig, make_wind_cases
from sims.rollout import ControllerStack, SimConfig, reference_table, rollout, simulate
from sims.sensors import SensorConfig
from sims.trajectory import constant_reference
from sims.vehicle import VehicleConfig
from sims.vehicle.dynamics import state_to_vec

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
        out[f"{name}_s"] = _time(lambda comp=comp: comp(CTRL))
    grads = comp(CTRL)
    leaves = jax.tree_util.tree_leaves(grads)
    out.update(batch=B, duration_s=duration_s, remat_segment_s=segment_s,
               grad_finite=bool(all(np.all(np.isfinite(np.asarray(x))) for x in leaves)),
               ratio_gradient_over_forward=out["gradient_s"] / out["forward_s"],
               process_max_rss_bytes=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
    return out


# ============================================================================ the flown stacks
FLOWN_STACKS = ("qft_fuzzy", "arducopter")
FLOWN_BATCHES = (256, 1024, 4096, 16384)
FLOWN_CASE = "square"          # optimize.joint.flights.CASES: the windy mission (wind, turbulence)
PLANT_STEP = ("one attitude tick (1/[loop] rate_hz = 2.5 ms) of one plant: its `substeps` RK4 "
              "steps of the vehicle with the rotor commands held, the wind (mean + Dryden) and "
              "disturbance terms, the sensors (noise, Euler filter, IMU filters), the navigation "
              "filter (at the position rate) and both controllers (position at its rate); "
              "plant_steps_per_s = batch x ticks / wall time of the run")


@dataclass
class FlownCase:
    """One flown case: the study, the case's geometry (the joint tuning's window of it), its
    trajectory, a Problem carrying what the joint-tuning loss reads, and per stack the
    differentiated parameters and their map to the flown ControllerStack."""

    study: Any
    geo: Any
    trajectory: Any
    problem: Any
    stacks: dict           # stack -> (parameters, parameters -> ControllerStack, what they are)


def flown_case(case: str = FLOWN_CASE, duration_s: float = 1.0) -> FlownCase:
    """``case`` (optimize.joint.flights.CASES) of the paper study cut to ``duration_s``, both
    stacks as flown. qft_fuzzy: the fuzzy + QFT stack with the structure paper.toml's [tuning]
    switches on (position integral, acceleration feedforward: what ``qftjax run`` flies after the
    joint tuning), at the tuning's start θ (the config's [design] controller and fuzzy maps; the
    start's projection into the QFT bounds changes values, not the program, and is skipped);
    differentiated in θ, as the tuner. arducopter: the stack as shipped (the [arducopter]
    preset), differentiated in its ArduPilot parameters (the same loss)."""
    from optimize.joint import flights as fl
    from optimize.joint import params as pm
    from optimize.joint import train as tr
    from optimize.joint.config import tuning_config
    from optimize.structures import PAPER_CONTROLLER
    from sims.scenarios import build_stacks, scenario_cases
    from sims.study import load_study
    study = load_study("paper")
    tcfg = tuning_config(study)
    geo = fl.geometry(study, case, duration_s)
    scen, name = fl.CASES[case]
    traj = next(c.trajectory for c in scenario_cases(scen, study.scenario(scen).to_dict()) if c.name == name)
    stacks, _ = build_stacks(study)
    q = stacks["qft_fuzzy"]
    pos, mass = q.position, study.fuzzy.mass_kg
    if tcfg.position_integral and pos.ki is None:
        pos = tr.position_with_integral(pos, study.fuzzy, mass)
    if tcfg.acceleration_feedforward and pos.ff is None:
        pos = replace(pos, ff=jnp.full(3, pm.DEFAULT_FEEDFORWARD, jnp.float64),
                      ff_mass_kg=jnp.asarray(mass, jnp.float64))
    C, F = study.problem.controller, study.problem.prefilter
    theta0, pf = pm.initial_theta(pos, C, F, tcfg.position_integral,
                                  None if pos.ki is None else np.asarray(pos.ki),
                                  np.asarray(pos.ff) if tcfg.acceleration_feedforward else None)
    template = pm.JointTemplate(pos, q.attitude, PAPER_CONTROLLER, pf, mass, tcfg.position_integral,
                                tcfg.acceleration_feedforward)
    om = float(study.vehicle.nominal_dict()["omega_max"])
    P = tr.Problem(study, tcfg, template, theta0, None, {}, "", {}, [geo], [], stacks["arducopter"], om)
    a = stacks["arducopter"]
    ardu = lambda prm: ControllerStack(replace(a.position, params=prm), replace(a.attitude, params=prm))  # noqa: E731
    return FlownCase(study, geo, traj, P, {
        "qft_fuzzy": (theta0, template.stack, "theta: fuzzy breakpoints and universes, integral "
                      "and feedforward gains, QFT controller and prefilter (optimize.joint.params)"),
        "arducopter": (a.position.params, ardu, "the ArduPilot parameters (ArduCopterParams leaves)")})


def _loss_fns(fc: FlownCase, stack: str):
    """Jitted (forward loss, value and gradient) of the joint-tuning loss of ``stack`` in its
    parameters, on the flight arguments of ``optimize.joint.train.case_args``."""
    from optimize.joint import train as tr
    P, geo = fc.problem, fc.geo
    _, make, _ = fc.stacks[stack]

    def loss(tree, *args):
        agg, (terms, _) = tr.case_loss(P, make(tree), *args, geo.cfg, geo.disturbed_axis)
        return agg, terms
    fwd = jax.jit(lambda tree, *args: loss(tree, *args)[0])
    if stack == "qft_fuzzy":
        grad = tr.grad_fn(P, geo)          # the tuner's own compiled step
    else:
        grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
    return fwd, grad


def _numpy_flown(fs, stack, fc: FlownCase, n_ticks: int, workers: int, noise: str = "generator"):
    """NumPy reference on the flight set, ``workers`` shards on threads; after one warm-up
    position tick, ``n_ticks`` attitude ticks timed. ``noise``: "generator" (NumPy's PCG64) or
    "threefry" (the JAX side's counter-based draws, replicated)."""
    geo, study = fc.geo, fc.study
    B = fs.size
    size = -(-B // workers)
    cfg = replace(geo.cfg, record_every=0)
    sims = [FlownNumpySim(fs.params.index(slice(s, s + size)), fs.wind.index(slice(s, s + size)), stack,
                          geo.ref_tab, geo.dist, cfg, study.sensors, study.navigation, dtype=np.float32,
                          seed=s, noise=noise, key=fs.key, sample_ids=np.arange(s, min(s + size, B)))
            for s in range(0, B, size)]
    for sim in sims:
        sim.run(cfg.ratio)
    t = time.perf_counter()
    if len(sims) == 1:
        sims[0].run(n_ticks)
    else:
        with ThreadPoolExecutor(max_workers=len(sims)) as pool:
            list(pool.map(lambda sim: sim.run(n_ticks), sims))
    dt = time.perf_counter() - t
    return dict(workers=len(sims), ticks=n_ticks, run_s=dt, plant_steps_per_s=B * n_ticks / dt, noise=noise)


def flown_row(fc: FlownCase, stack: str, B: int, numpy_ticks: int, gradient: bool = True,
              repeats: int = 2) -> dict:
    """One ``flown`` row: JAX forward (simulate, one shard per core), NumPy reference (best of one
    thread and one per core), the joint-tuning loss's gradient over its forward (one jitted call
    each), compile times apart."""
    from optimize.joint import flights as fl
    from optimize.joint import train as tr
    from sims.rollout import check_inputs
    geo, study = fc.geo, fc.study
    n_wind = 2
    fs = fl.draw(study, geo, max(1, B // n_wind), n_wind, seed=0)
    tree, make, what = fc.stacks[stack]
    ctrl = make(tree)
    cfg = replace(geo.cfg, record_every=0, workers=0)
    nav = fl.navigation_of(study)
    sim = lambda k: simulate(fs.params, fs.wind, ctrl, fc.trajectory, geo.dist, cfg, key=k,  # noqa: E731
                             sensors=study.sensors, navigation=nav)
    t0 = time.perf_counter()
    r = sim(fs.key)
    jax.block_until_ready(r)
    first = time.perf_counter() - t0
    run_s = _time(lambda: sim(fs.key), repeats)
    # simulate's host-side work per call (validation, the reference table evaluated eagerly)
    t0 = time.perf_counter()
    check_inputs(fs.params, fs.wind, cfg, geo.dist, nav)
    jax.block_until_ready(reference_table(fc.trajectory, cfg))
    host_s = time.perf_counter() - t0
    ticks = cfg.n_pos * cfg.ratio
    cores = os.cpu_count() or 1
    npy = [_numpy_flown(fs, ctrl, fc, numpy_ticks, 1)]
    if cores > 1:
        npy.append(_numpy_flown(fs, ctrl, fc, numpy_ticks, cores))
    best_np = max(npy, key=lambda d: d["plant_steps_per_s"])
    npy_tf = _numpy_flown(fs, ctrl, fc, numpy_ticks, 1, "threefry")
    row = dict(stack=stack, batch=fs.size, plant_steps_per_s=fs.size * ticks / run_s,
               numpy_plant_steps_per_s=best_np["plant_steps_per_s"], gradient_over_forward=None,
               substeps=cfg.substeps, scenario=geo.name, flight_s=cfg.duration_s, ticks=ticks,
               compile_s=max(first - run_s, 0.0), first_call_s=first, run_s=run_s, repeats=repeats,
               host_overhead_s=host_s, shards=max(1, min(cores, fs.size // 128)),
               n_ok=int(np.sum(np.asarray(r.status) == 0)),
               ratio_jax_over_numpy=fs.size * ticks / run_s / best_np["plant_steps_per_s"],
               numpy_threefry_plant_steps_per_s=npy_tf["plant_steps_per_s"], numpy=npy + [npy_tf])
    if gradient:
        fwd, grad = _loss_fns(fc, stack)
        args = tr.case_args(fs)
        t0 = time.perf_counter()
        jax.block_until_ready(fwd(tree, *args))
        f_first = time.perf_counter() - t0
        f_s = _time(lambda: fwd(tree, *args), repeats)
        t0 = time.perf_counter()
        out = grad(tree, *args)
        jax.block_until_ready(out)
        g_first = time.perf_counter() - t0
        g_s = _time(lambda: grad(tree, *args), repeats)
        leaves = jax.tree_util.tree_leaves(out[1])
        row.update(gradient_over_forward=g_s / f_s, loss_forward_s=f_s, gradient_s=g_s,
                   loss_forward_compile_s=max(f_first - f_s, 0.0), gradient_compile_s=max(g_first - g_s, 0.0),
                   gradient_finite=bool(all(np.all(np.isfinite(np.asarray(x))) for x in leaves)),
                   gradient_wrt=what, n_parameters=int(sum(np.size(x) for x in jax.tree_util.tree_leaves(tree))),
                   loss_plant_steps_per_s=fs.size * ticks / f_s)
    return row


def flown_rows(quick: bool = False, stacks=FLOWN_STACKS, batches=None, duration_s: float | None = None,
               gradient: bool | None = None, numpy_ticks: int | None = None) -> dict:
    """The ``flown`` part of the result: a row per stack and batch size. Quick: batch 256, 0.1 s
    flights, no gradient (its compile alone takes minutes on a shared 2-core CPU)."""
    batches = ((256,) if quick else FLOWN_BATCHES) if batches is None else tuple(batches)
    duration = (0.1 if quick else 1.0) if duration_s is None else duration_s
    gradient = (not quick) if gradient is None else gradient
    numpy_ticks = (8 if quick else 40) if numpy_ticks is None else numpy_ticks
    fc = flown_case(FLOWN_CASE, duration)
    # one timed warm call at the largest batches (each is seconds to minutes on a 2-core CPU)
    rows = [flown_row(fc, st, B, numpy_ticks, gradient, repeats=2 if B <= 1024 else 1)
            for st in stacks for B in batches]
    cfg = fc.geo.cfg
    return dict(flown=rows, flown_config=dict(
        scenario=FLOWN_CASE, window_s=cfg.duration_s, dtype=cfg.dtype, att_rate_hz=cfg.att_rate_hz,
        pos_rate_hz=cfg.pos_rate_hz, substeps=cfg.substeps, turbulence=cfg.turbulence,
        sensor_noise=cfg.sensor_noise, navigation=bool(fc.study.navigation.enabled),
        plant_step=PLANT_STEP,
        forward=("plant_steps_per_s: sims.rollout.simulate end to end (record_every 0, one shard per "
                 "core on threads, as the scenarios' Monte Carlo), best of `repeats` warm calls; "
                 "compile_s = first call - best warm call; host_overhead_s: simulate's per-call "
                 "host work (input checks, the reference table), included in run_s"),
        gradient=("gradient_over_forward = jitted value_and_grad of the joint-tuning loss "
                  "(optimize.joint.train: [tuning] weights and aggregation, series every position "
                  "tick) over the jitted forward of the same loss, same batch, one call each"
                  if gradient else "skipped (quick mode: the gradient's compile alone takes minutes)"),
        numpy=("numpy_plant_steps_per_s: experiments.benchmarks.numpy_flown.FlownNumpySim (float32, "
               "noise from NumPy's PCG64 Generator: the same distributions, other draws), best of one "
               "thread and one per core; timed over `ticks` attitude ticks after a warm-up position tick "
               "(its cost per tick does not depend on the flight length); it shares the batch-independent "
               "navigation covariance and skips exact-zero terms (see its module doc). "
               "numpy_threefry_plant_steps_per_s: the same, one thread, drawing the JAX side's "
               "counter-based Threefry noise (replicated in NumPy), the RNG the JAX side pays for"),
        samples="optimize.joint.flights.draw(seed 0): batch/2 plants x 2 wind cases of [vehicle], [wind]"))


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
    simple = [dict(stack="simple_pid", batch=j["batch"], plant_steps_per_s=j["plant_steps_per_s"],
                   numpy_plant_steps_per_s=n["plant_steps_per_s"],
                   gradient_over_forward=None if grad is None or j["batch"] != grad["batch"] else
                   grad["ratio_gradient_over_forward"], substeps=cfg.substeps, shards=j["workers"],
                   flight_s=cfg.duration_s)
              for j, n in zip(best_of(jx1, jxn), best_of(npy1, npyn))]
    flown = flown_rows(quick)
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
        simple_pid=simple,
        **flown,
        summary="; ".join(f"{r['stack']} B={r['batch']}: {r['plant_steps_per_s']:.3g} steps/s "
                          f"(NumPy {r['numpy_plant_steps_per_s']:.3g}), grad/fwd "
                          + (f"{r['gradient_over_forward']:.2f}" if r['gradient_over_forward'] else "-")
                          for r in flown["flown"]),
        targets=dict(plant_steps_per_s_10M=best >= 1e7, vs_numpy_5x=min(r_cores) >= 5.0,
                     gradient_le_5x_forward=None if grad is None else
                     grad["ratio_gradient_over_forward"] <= 5.0,
                     gradient_peak_under_4GiB=None if grad is None else
                     grad.get("gradient_peak_bytes", 0) < 4 * 2 ** 30),
        wall_s=time.perf_counter() - t_start,
    )


if __name__ == "__main__":
    import argparse
    import json

    import qftjax
    qftjax.enable_x64()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--flown-only", action="store_true", help="only the flown rows")
    ap.add_argument("--stacks", default=",".join(FLOWN_STACKS))
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes")
    ap.add_argument("--flight-s", type=float, default=None)
    ap.add_argument("--no-gradient", action="store_true")
    a = ap.parse_args()
    if a.flown_only:
        out = flown_rows(a.quick, tuple(a.stacks.split(",")),
                         None if a.batches is None else [int(b) for b in a.batches.split(",")],
                         a.flight_s, False if a.no_gradient else None)
        out.update(cpu_count=os.cpu_count(), load_average=list(os.getloadavg()))
    else:
        out = run(quick=a.quick)
    print(json.dumps(out, indent=1))
