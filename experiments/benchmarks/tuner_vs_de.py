"""Benchmark: the optax QFT tuner vs scipy.optimize.differential_evolution on the same
reparameterised objective (20·log10 k_hf) and constraints (first-round template, bounds at the
design frequencies, dense-grid specs, nominal stability), measured in the same process.

Each problem runs in a fresh Python process (so "cold" really includes every compilation):

1. tuner, cold: the whole ``tune`` (rounds, prefilter, worst-case search, verifier) in the
   fresh process; then warm: the same call again (compiled functions reused);
2. DE, cold: build its vectorised objective (one jitted, vmapped forward pass of the same
   objective and constraint function) and run it, compile included; then warm: the same DE run
   with the compiled objective reused.

DE: scipy defaults (``popsize=15``, ``maxiter=1000``, ``tol=0.01``, ``mutation=(0.5, 1)``,
``recombination=0.7``, ``init="latinhypercube"``) run to its own convergence, ``vectorized=True``
(hence ``updating="deferred"``), ``polish=False`` (the polish is a gradient method on the
non-smooth penalty, one point per call). Constraint handling: the penalty
f + 1000·max(0, -min margin) (a feasible point always beats an infeasible one). Box: the
tuner's box on theta (clip ±12, log-frequencies as the tuner), narrowed to the span of the
tuner's classical seeds ± 2 (the same prior information the tuner starts from). The gain
compared is each method's best *feasible* k_hf on this same round-1 constraint set; the tuner's
verified result (after worst-case rounds) and the classical verifier's verdict on DE's design
are reported beside it. Load averages are recorded with every timing.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

NAME = "tuner_vs_de"
PROBLEMS = ("paper", "textbook_integrator", "textbook_lightly_damped", "textbook_wide_gain")


def _load():
    return [round(x, 2) for x in os.getloadavg()]


def _one(name: str, quick: bool) -> dict:
    import jax
    import jax.numpy as jnp
    from scipy.optimize import differential_evolution

    from qftjax.verify import _bucket, verify
    from sims.study import load_study
    from optimize.constraints import _constraint_fn, build_problem
    from optimize.loop import controller_tf
    from optimize.prefilter import prefilter_tf
    from optimize.qft_tuner import _pad, options_from_config, prefilter_seeds, template_samples, tune
    from optimize.seeding import classical_seeds

    cfg = load_study(name).problem
    tune_table = cfg.tune or {"integrators": 1, "real_zeros": 2, "prefilter": {"real_zeros": 2, "real_poles": 2}}
    structure, opts = options_from_config(cfg, tune_table)
    specs = list(cfg.specs)
    ref = (cfg.controller, cfg.prefilter)
    out = {"problem": name, "structure": structure.to_dict(), "n_starts": opts.n_starts}

    # ---------------------------------------------------------------- tuner, cold then warm
    tuner = {}
    for phase in ("cold", "warm"):
        l0 = _load()
        t0 = time.perf_counter()
        res = tune(cfg.plant, specs, cfg.frequencies_rad_s, structure, opts, progress=False, reference=ref)
        tuner[phase] = {"wall_time_s": time.perf_counter() - t0, "load_before": l0, "load_after": _load(),
                        "search_time_s": res.search_time_s, "verify_time_s": res.verify_time_s}
    r1 = res.rounds[0]
    tuner.update({"hf_gain_round1": r1["best_hf_gain"] if r1["n_feasible_starts"] else None,
                  "n_feasible_starts_round1": r1["n_feasible_starts"], "hf_gain": res.hf_gain,
                  "verified": bool(res.passed), "status": res.status, "rounds": len(res.rounds),
                  "solver_round1": r1.get("solver")})
    out["tuner"] = tuner

    # ---------------------------------------------------------------- DE on the round-1 problem
    pf = opts.prefilter if any(s.kind == "tracking" for s in specs) else None
    samples = template_samples(cfg.plant, opts.n_sobol, opts.seed)
    problem = build_problem(structure, cfg.plant, specs, _pad(samples, _bucket(len(next(iter(samples.values()))))),
                            cfg.frequencies_rad_s, opts.discrete, opts.n_dense, prefilter=pf,
                            tracking_margin_db=opts.tracking_margin_db)
    nC = structure.n_params
    cfn = _constraint_fn(structure, pf)
    seeds = classical_seeds(structure, cfg.plant.nominal(), cfg.frequencies_rad_s, opts.n_starts, opts.seed)
    lo, hi = structure.bounds(None)
    if pf is not None:
        seeds = np.concatenate([seeds, prefilter_seeds(pf, specs, opts.n_starts, opts.seed)], -1)
        l2, h2 = pf.bounds(None)
        lo, hi = np.concatenate([lo, l2]), np.concatenate([hi, h2])
    box = [(max(a, float(s.min()) - 2.0), min(b, float(s.max()) + 2.0)) for a, b, s in zip(lo, hi, seeds.T)]
    box = [(a, b) if b > a else (a - 1.0, a + 1.0) for a, b in box]
    margin = opts.solver.margin_db
    maxiter = 60 if quick else 1000
    de = {"settings": {"popsize": 15, "maxiter": maxiter, "tol": 0.01, "polish": False, "vectorized": True,
                       "updating": "deferred", "seed": 0, "penalty": "f + 1000*max(0, -(min margin - margin_db))",
                       "margin_db": margin, "box": box}}
    fwd = None
    for phase in ("cold", "warm"):
        l0 = _load()
        t0 = time.perf_counter()
        if fwd is None:
            def one(th):
                c = cfn(th, problem.data)
                return 20.0 * jnp.log10(structure.hf_gain(th[:nC])), jnp.min(c)
            fwd = jax.jit(jax.vmap(one))
        evals = [0]

        def batch(x):  # x: (n, S)
            evals[0] += x.shape[1]
            f, c = (np.asarray(a) for a in fwd(jnp.asarray(np.ascontiguousarray(x.T), dtype=jnp.float64)))
            f = np.where(np.isfinite(f), f, 1e6)
            c = np.where(np.isfinite(c), c, -1e3)
            return f + 1e3 * np.maximum(0.0, margin - c)
        r = differential_evolution(batch, box, vectorized=True, updating="deferred", seed=0, maxiter=maxiter,
                                   popsize=15, tol=0.01, polish=False)
        de[phase] = {"wall_time_s": time.perf_counter() - t0, "load_before": l0, "load_after": _load(),
                     "n_evaluations": evals[0], "n_generations": int(r.nit), "converged": bool(r.success),
                     "message": str(r.message)}
    f_de, c_de = (float(np.asarray(a)[0]) for a in fwd(jnp.asarray(r.x[None], dtype=jnp.float64)))
    feas = bool(c_de >= 0)
    de.update({"hf_gain": float(10 ** (f_de / 20)) if feas else None, "feasible": feas, "min_margin_db": c_de,
               "best_hf_gain_even_if_infeasible": float(10 ** (f_de / 20))})
    if feas:  # the classical verifier's verdict on DE's design (no worst-case rounds for DE)
        C = controller_tf(structure, r.x[:nC])
        F = None if pf is None else prefilter_tf(pf, r.x[nC:])
        v = verify(cfg.plant, C, F, specs, template_samples=samples, design_omegas=cfg.frequencies_rad_s,
                   n_random=opts.n_verify_random, seed=opts.seed,
                   loop=opts.discrete).to_json()
        de["verified"] = bool(v["passed"])
    else:
        de["verified"] = False
    out["differential_evolution"] = de
    g_t, g_d = tuner["hf_gain_round1"], de["hf_gain"]
    out["ratios"] = {
        "hf_gain_tuner_round1_over_de": (g_t / g_d) if (g_t and g_d) else None,
        "time_cold_tuner_over_de": tuner["cold"]["wall_time_s"] / de["cold"]["wall_time_s"],
        "time_warm_tuner_over_de": tuner["warm"]["wall_time_s"] / de["warm"]["wall_time_s"]}
    out["targets"] = {
        "gain_equal_or_lower": None if g_t is None else bool(g_d is None or g_t <= g_d * (1 + 1e-3)),
        "time_under_tenth_cold": out["ratios"]["time_cold_tuner_over_de"] < 0.1,
        "time_under_tenth_warm": out["ratios"]["time_warm_tuner_over_de"] < 0.1}
    return out


def run(quick: bool = False) -> dict:
    names = PROBLEMS[:2] if quick else PROBLEMS
    rows = []
    for n in names:  # one fresh process per problem: cold timings include every compilation
        cmd = [sys.executable, "-m", "experiments.benchmarks.tuner_vs_de", "--one", n] + (["--quick"] if quick else [])
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=os.path.dirname(os.path.dirname(os.path.dirname(
            os.path.abspath(__file__)))))
        if p.returncode != 0:
            rows.append({"problem": n, "error": p.stderr[-2000:]})
            continue
        rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
    return {"name": NAME, "quick": quick, "problems": rows, "cpu_count": os.cpu_count(),
            "note": ("tuner time: the whole tune (rounds, prefilter, worst-case search, verifier); DE time: its "
                     "search on the round-1 constraint set (objective build and compile included when cold). "
                     "Timings on a shared machine: see the load averages.")}


if __name__ == "__main__":
    if "--one" in sys.argv:
        print(json.dumps(_one(sys.argv[sys.argv.index("--one") + 1], "--quick" in sys.argv), default=float))
    else:
        print(json.dumps(run(quick="--quick" in sys.argv), indent=1, default=float))
