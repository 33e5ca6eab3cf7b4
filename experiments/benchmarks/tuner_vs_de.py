"""Benchmark: the QFT tuner vs scipy's differential evolution and CMA-ES (``cma``, the ``bench``
extra), each delivering a *verified* design, on the paper problem and the textbook configs.

Every method runs in its own fresh Python process (so "cold" includes every compilation it
needs), then once more in that process ("warm"):

* **tuner**: the whole ``optimize.qft_tuner.tune`` (Sobol screening, batched augmented-Lagrangian
  solve, prefilter fit, worst-case plant rounds, the classical verifier);
* **DE** (``scipy.optimize.differential_evolution``, scipy's defaults: popsize 15, maxiter 1000,
  tol 0.01, latin-hypercube init, run to its own convergence; ``vectorized=True``) and **CMA-ES**
  (``cma.fmin2`` from the best classical seed, sigma0 = 0.1 of the box in normalised
  coordinates, IPOP with 2 restarts) on the tuner's round-1 problem (template, bounds at the
  design frequencies, dense-grid specs, nominal stability), with the penalty f + 1000·max(0, -c),
  c the worst margin minus its requirement (the tuner's own feasibility test; a feasible point
  always beats an infeasible one), in the span of 64 classical seeds ± 2 (log units; the tuner's
  screening box is that span ± 1). Then the **feasibility-restoring polish**: the tuner's own
  rounds from that single point (``n_starts = 1``, no screening: the AL solve, the SLSQP polish,
  the prefilter fit, worst-case plants and the verifier), so their result is verified exactly
  like the tuner's.

The gains compared are verified HF gains k_hf. A method's time is what it takes to deliver its
verified design: search + polish (+ verification); its search time alone is reported beside it.
Targets (issue 10): tuner k_hf <= 1.02 x the best verified k_hf of DE and of CMA-ES; tuner warm
time <= DE's warm time; tuner cold-process time <= 2 x DE's cold-process time. Load averages are
recorded with every timing (the machine is shared).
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
METHODS = ("tuner", "differential_evolution", "cma_es")
GAIN_TOLERANCE = 1.02


def _load():
    return [round(x, 2) for x in os.getloadavg()]


def _setup(name: str):
    import qftjax
    qftjax.enable_x64()
    from sims.study import load_study
    from optimize.qft_tuner import options_from_config
    cfg = load_study(name).problem
    tune_table = cfg.tune or {"integrators": 1, "real_zeros": 2, "prefilter": {"real_zeros": 2, "real_poles": 2}}
    structure, opts = options_from_config(cfg, tune_table)
    return cfg, structure, opts, list(cfg.specs)


def _tuner(name: str, quick: bool) -> dict:
    from optimize.qft_tuner import tune
    cfg, structure, opts, specs = _setup(name)
    out = {"structure": structure.to_dict(), "n_starts": opts.n_starts, "n_screen": opts.n_screen}
    for phase in ("cold", "warm"):
        l0, t0 = _load(), time.perf_counter()
        res = tune(cfg.plant, specs, cfg.frequencies_rad_s, structure, opts, progress=False,
                   reference=(cfg.controller, cfg.prefilter))
        out[phase] = {"wall_time_s": time.perf_counter() - t0, "load_before": l0, "load_after": _load(),
                      "search_time_s": res.search_time_s, "verify_time_s": res.verify_time_s}
    r1 = res.rounds[0]
    out.update({"hf_gain": res.hf_gain if res.passed else None, "hf_gain_even_if_unverified": res.hf_gain,
                "verified": bool(res.passed), "status": res.status, "rounds": len(res.rounds),
                "screening": r1.get("screening"), "n_feasible_starts_round1": r1["n_feasible_starts"],
                "hf_gain_round1": r1["best_hf_gain"] if r1["n_feasible_starts"] else None,
                "controller": res.structure.describe(res.theta)})
    return out


def _round1(cfg, structure, opts, specs):
    """The tuner's round-1 problem, its jitted (objective, min margin) and the search box."""
    import jax
    import jax.numpy as jnp

    from qftjax.uncertainty import bucket_size, pad_samples
    from optimize.constraints import build_problem, constraint_fn
    from optimize.qft_tuner import SPAN_SEEDS, prefilter_seeds, template_samples, tuner_box
    from optimize.seeding import classical_seeds
    pf = opts.prefilter if any(s.kind == "tracking" for s in specs) else None
    samples = template_samples(cfg.plant, opts.n_sobol, opts.seed)
    problem = build_problem(structure, cfg.plant, specs, pad_samples(samples, bucket_size(len(next(iter(samples.values()))))),
                            cfg.frequencies_rad_s, opts.discrete, opts.n_dense, prefilter=pf,
                            tracking_margin_db=opts.tracking_margin_db)
    nC = structure.n_params
    cfn = constraint_fn(structure, pf)
    seeds = classical_seeds(structure, cfg.plant.nominal(), cfg.frequencies_rad_s, SPAN_SEEDS, opts.seed)
    # the tuner's own box (its root cap included): every method optimises the same problem
    lo, hi = tuner_box(structure, pf, cfg.plant.nominal(), cfg.frequencies_rad_s, opts)
    if pf is not None:
        seeds = np.concatenate([seeds, prefilter_seeds(pf, specs, SPAN_SEEDS, opts.seed)], -1)
    box = [(max(a, float(s.min()) - 2.0), min(b, float(s.max()) + 2.0)) for a, b, s in zip(lo, hi, seeds.T)]
    box = [(a, b) if b > a else (a - 1.0, a + 1.0) for a, b in box]
    req = jnp.asarray(problem.required)

    def one(th):
        return 20.0 * jnp.log10(structure.hf_gain(th[:nC])), jnp.min(cfn(th, problem.data) - req)
    return problem, pf, nC, jax.jit(jax.vmap(one)), box, seeds


def _penalised(fwd, counter: list, pad: int):
    """Batch penalty f + 1000·max(0, -c) for rows of x, c = the worst margin minus its requirement
    (the tuner's feasibility test); calls padded to a multiple of ``pad`` rows (few shapes)."""
    import jax.numpy as jnp

    def batch(x):
        x = np.asarray(x, np.float64)
        n = x.shape[0]
        counter[0] += n
        m = -(-n // pad) * pad
        xp = np.concatenate([x, np.repeat(x[-1:], m - n, 0)]) if m > n else x
        f, c = (np.asarray(a)[:n] for a in fwd(jnp.asarray(xp)))
        f = np.where(np.isfinite(f), f, 1e6)
        c = np.where(np.isfinite(c), c, -1e3)
        return f + 1e3 * np.maximum(0.0, -c), f, c
    return batch


def _de_search(batch, box, quick: bool, seeds):
    from scipy.optimize import differential_evolution
    r = differential_evolution(lambda x: batch(x.T)[0], box, vectorized=True, updating="deferred", seed=0,
                               maxiter=60 if quick else 1000, popsize=15, tol=0.01, polish=False)
    return r.x, {"n_generations": int(r.nit), "converged": bool(r.success), "message": str(r.message)}


def _cma_search(batch, box, quick: bool, seeds):
    """CMA-ES from the best classical seed (by penalty; the tuner's own prior information),
    sigma0 = 0.1 of the box per coordinate, IPOP restarts."""
    from qftjax.optional import import_optional
    cma = import_optional("cma", "the tuner_vs_de benchmark's CMA-ES baseline")
    lo, hi = (np.array(a, float) for a in zip(*box))
    x0 = np.clip((seeds[int(np.argmin(batch(seeds)[0]))] - lo) / (hi - lo), 0.0, 1.0)

    def fn(u):  # normalised coordinates u in [0, 1]^n
        return batch(lo + np.clip(np.asarray(u), 0, 1) * (hi - lo))[0].tolist()
    opts = {"bounds": [0, 1], "seed": 1, "verbose": -9, "maxfevals": 2000 if quick else 30000}
    x, es = cma.fmin2(None, x0, 0.1, opts, parallel_objective=fn,
                      restarts=0 if quick else 2, incpopsize=2)
    xb = es.result.xbest if es.result.xbest is not None else x
    return lo + np.clip(xb, 0, 1) * (hi - lo), {"n_iterations": int(es.result.iterations),
                                               "stop": {k: str(v) for k, v in es.stop().items()}}


def _baseline(name: str, method: str, quick: bool) -> dict:
    """DE or CMA-ES search, then the feasibility-restoring polish and verification, cold then warm."""
    from dataclasses import replace

    from optimize.loop import controller_tf
    from optimize.prefilter import prefilter_tf
    from optimize.qft_tuner import tune
    cfg, structure, opts, specs = _setup(name)
    evals = [0]
    out = {"settings": {"penalty": "f + 1000*max(0, -min(margin - required))"},
           "polish": "optimize.qft_tuner.tune from the point alone: n_starts = 1, n_screen = 0"}
    built = None
    search = _de_search if method == "differential_evolution" else _cma_search
    for phase in ("cold", "warm"):
        l0, t0 = _load(), time.perf_counter()
        if built is None:
            built = _round1(cfg, structure, opts, specs)
        problem, pf, nC, fwd, box, seeds = built
        batch = _penalised(fwd, evals, 128 if method == "differential_evolution" else 16)
        evals[0] = 0
        x, info = search(batch, box, quick, seeds)
        t_search = time.perf_counter() - t0
        _, f_x, c_x = batch(x[None])
        C = controller_tf(structure, x[:nC])
        F = None if pf is None else prefilter_tf(pf, x[nC:])
        res = tune(cfg.plant, specs, cfg.frequencies_rad_s, structure, replace(opts, n_starts=1, n_screen=0),
                   progress=False, reference=(C, F))
        out[phase] = {"wall_time_s": time.perf_counter() - t0, "search_time_s": t_search,
                      "polish_time_s": time.perf_counter() - t0 - t_search, "load_before": l0,
                      "load_after": _load(), "n_evaluations": evals[0], **info}
    out["settings"]["box"] = box
    out.update({"search_hf_gain": float(10 ** (f_x[0] / 20)), "search_min_margin_db": float(c_x[0]),
                "search_feasible": bool(c_x[0] >= 0),
                "hf_gain": res.hf_gain if res.passed else None, "hf_gain_even_if_unverified": res.hf_gain,
                "verified": bool(res.passed), "status": res.status,
                "controller": res.structure.describe(res.theta)})
    return out


def _one(name: str, method: str, quick: bool) -> dict:
    return _tuner(name, quick) if method == "tuner" else _baseline(name, method, quick)


def _compare(row: dict) -> None:
    t, d, c = (row.get(m, {}) for m in METHODS)
    best = [x["hf_gain"] for x in (d, c) if x.get("hf_gain")]
    g = t.get("hf_gain")
    row["ratios"] = {
        "hf_gain_tuner_over_best_baseline": (g / min(best)) if (g and best) else None,
        "hf_gain_tuner_over_de": (g / d["hf_gain"]) if (g and d.get("hf_gain")) else None,
        "hf_gain_tuner_over_cma_es": (g / c["hf_gain"]) if (g and c.get("hf_gain")) else None,
        "time_warm_tuner_over_de": (t["warm"]["wall_time_s"] / d["warm"]["wall_time_s"]) if "warm" in t and "warm" in d else None,
        "time_cold_tuner_over_de": (t["cold"]["wall_time_s"] / d["cold"]["wall_time_s"]) if "cold" in t and "cold" in d else None}
    r = row["ratios"]
    row["targets"] = {
        "gain_within_2_percent_of_best_baseline": None if g is None else bool(not best or g <= GAIN_TOLERANCE * min(best)),
        "warm_time_at_most_de": None if r["time_warm_tuner_over_de"] is None else bool(r["time_warm_tuner_over_de"] <= 1.0),
        "cold_time_at_most_twice_de": None if r["time_cold_tuner_over_de"] is None else bool(r["time_cold_tuner_over_de"] <= 2.0)}


def run(quick: bool = False) -> dict:
    names = PROBLEMS[:2] if quick else PROBLEMS
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    rows = []
    for n in names:
        row = {"problem": n}
        for m in METHODS:   # one fresh process per problem and method: cold timings include every compilation
            cmd = [sys.executable, "-m", "experiments.benchmarks.tuner_vs_de", "--one", n, m] + (["--quick"] if quick else [])
            p = subprocess.run(cmd, capture_output=True, text=True, cwd=root)
            if p.returncode != 0:
                row[m] = {"error": p.stderr[-2000:]}
                continue
            row[m] = json.loads(p.stdout.strip().splitlines()[-1])
        _compare(row)
        rows.append(row)
    met = [r["targets"] for r in rows]
    return {"name": NAME, "quick": quick, "problems": rows, "cpu_count": os.cpu_count(),
            "all_targets_met": all(v is True for t in met for v in t.values()),
            "note": ("times: each method in its own fresh process (cold) and again in it (warm); a baseline's "
                     "time is its search plus the feasibility-restoring polish and verification (what delivers "
                     "a verified design), its search alone is reported as search_time_s. Shared machine: see "
                     "the load averages.")}


if __name__ == "__main__":
    if "--one" in sys.argv:
        i = sys.argv.index("--one")
        print(json.dumps(_one(sys.argv[i + 1], sys.argv[i + 2], "--quick" in sys.argv), default=float))
    else:
        print(json.dumps(run(quick="--quick" in sys.argv), indent=1, default=float))
