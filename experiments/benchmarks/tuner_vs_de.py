"""Benchmark: the optax QFT tuner vs scipy.optimize.differential_evolution on the same
reparameterised objective (20·log10 k_hf) and constraints (first-round template, bounds at the
design frequencies, dense-grid specs, nominal stability), measured in the same run.

DE minimises f + 1000·max(0, -min margin) (a feasible point always beats an infeasible one),
population evaluated in one vectorised call; its best feasible k_hf is then compared with the
tuner's first-round k_hf on the *same* constraint set (the tuner's full result, verified by the
classical verifier, is reported alongside).
"""
from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np
from scipy.optimize import differential_evolution

NAME = "tuner_vs_de"
PROBLEMS = ("paper", "textbook_integrator", "textbook_lightly_damped", "textbook_wide_gain")


def _one(name: str, quick: bool) -> dict:
    from qftjax.config import load_config
    from optimize.constraints import _constraint_fn, build_problem
    from optimize.qft_tuner import options_from_config, template_samples, tune
    from optimize.solver import make_solver

    cfg = load_config(name)
    # the paper config ships the hand design; tune the paper's structure K(s+z1)(s+z2)/s with a
    # biproper 2-zero/2-pole prefilter (the sampled loop's tracking check runs up to Nyquist)
    tune_table = cfg.tune or {"integrators": 1, "real_zeros": 2, "prefilter": {"real_zeros": 2, "real_poles": 2}}
    structure, opts = options_from_config(cfg, tune_table)
    t0 = time.perf_counter()
    res = tune(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, structure, opts, progress=False)
    t_tuner = time.perf_counter() - t0
    r1 = res.rounds[0]

    # DE on the same round-1 problem (same template, same constraint function)
    has_tr = any(s.kind == "tracking" for s in cfg.specs)
    pf = opts.prefilter if has_tr else None
    samples = template_samples(cfg.plant, opts.n_sobol, opts.seed)
    problem = build_problem(structure, cfg.plant, list(cfg.specs), samples, cfg.frequencies_rad_s, opts.discrete,
                            opts.n_dense, prefilter=pf, tracking_margin_db=opts.tracking_margin_db)
    nC = structure.n_params
    n = nC + (pf.n_params if pf is not None else 0)
    _, evaluate = make_solver(lambda th: 20.0 * jnp.log10(structure.hf_gain(th[:nC])), _constraint_fn(structure, pf),
                              opts.solver)
    evals = [0]

    def batch(x):  # x: (n, S) for vectorized DE
        evals[0] += x.shape[1]
        f, c = evaluate(np.asarray(x.T), problem.data)
        return np.where(np.isfinite(f), f, 1e6) + 1e3 * np.maximum(0.0, -np.where(np.isfinite(c), c, -1e3))

    evaluate(np.zeros((1, n)), problem.data)  # compile outside the timed DE run
    t1 = time.perf_counter()
    de = differential_evolution(batch, [(-7.0, 7.0)] * n, vectorized=True, updating="deferred", seed=0,
                                maxiter=30 if quick else 300, popsize=10 if quick else 30, tol=1e-8, polish=False)
    t_de = time.perf_counter() - t1
    f_de, c_de = evaluate(de.x[None], problem.data)
    de_feasible = bool(c_de[0] >= 0)
    return {"problem": name, "structure": structure.to_dict(),
            "tuner": {"hf_gain_round1": r1["best_hf_gain"], "hf_gain": res.hf_gain, "verified": res.passed,
                      "status": res.status, "wall_time_s": t_tuner, "search_time_s": res.search_time_s,
                      "rounds": len(res.rounds)},
            "differential_evolution": {"hf_gain": float(10 ** (f_de[0] / 20)) if de_feasible else None,
                                       "feasible": de_feasible, "min_margin_db": float(c_de[0]), "wall_time_s": t_de,
                                       "n_evaluations": evals[0], "maxiter": 30 if quick else 300},
            "ratio_time_tuner_over_de": t_tuner / t_de,
            "ratio_hf_gain_tuner_over_de": (r1["best_hf_gain"] / float(10 ** (f_de[0] / 20))) if de_feasible else None}


def run(quick: bool = False) -> dict:
    names = PROBLEMS[:2] if quick else PROBLEMS
    rows = [_one(n, quick) for n in names]
    return {"name": NAME, "quick": quick, "problems": rows,
            "note": "tuner time includes verification and prefilter; DE time is its search only (compile excluded)"}


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=1, default=float))
