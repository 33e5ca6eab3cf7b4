"""Benchmark: the joint tuning's optimiser step (gradient through the simulator) — step time,
peak memory (fresh process per size, ru_maxrss), gradient/forward ratio — for 256 and 1024
samples × 30 s square-mission windows; and gradients (clipped Adam) vs CMA-ES (``cma``) on the
same fixed-training-set loss for the same wall time, judged by the loss on held-out test flights.

``--quick``: 8 and 32 samples × 5 s windows, a 60 s optimisation budget per method.
"""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import replace

NAME = "joint_tuning"


def _problem(duration_s: float, n_plants: int, n_wind: int, qft_start: str = "config"):
    import qftjax
    qftjax.enable_x64()
    from optimize.joint import train as tr
    from optimize.joint.config import TuningConfig
    from sims.study import load_study
    study = load_study("paper")
    t = TuningConfig(train_scenarios=("square",), train_duration_s=duration_s, train_plants=n_plants,
                     train_wind=n_wind, qft_start=qft_start, n_sobol=0, fresh_batches=False,
                     test_plants=n_plants, test_wind=n_wind)
    return tr, tr.build_problem(study, t)


def _worker(n_samples: int, duration_s: float) -> dict:
    import jax
    tr, P = _problem(duration_s, max(1, n_samples // 4), 4 if n_samples >= 4 else 1)
    fs = tr.train_batches(P, 0)[0]
    g = tr.grad_fn(P, fs.geo)
    f = tr.eval_fn(P, fs.geo)
    args = tr.case_args(fs)
    stack = P.template.stack(P.theta0)
    t0 = time.perf_counter()
    jax.block_until_ready(f(stack, *args))
    t_fc = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(f(stack, *args))
    t_f = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(g(P.theta0, *args))
    t_gc = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(g(P.theta0, *args))
    t_g = time.perf_counter() - t0
    return {"samples": fs.size, "mission_s": duration_s, "forward_s": t_f, "gradient_step_s": t_g,
            "gradient_forward_ratio": t_g / t_f, "forward_compile_s": t_fc - t_f, "gradient_compile_s": t_gc - t_g,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "load_avg": os.getloadavg()}


def _compare(duration_s: float, n_plants: int, n_wind: int, budget_s: float) -> dict:
    from qftjax.optional import import_optional
    cma = import_optional("cma", "the joint_tuning benchmark's CMA-ES baseline")
    import jax
    import numpy as np
    import optax
    from optimize.joint import params as pm
    # a verified start (the QFT tuner's design, projected inside the bounds with the extra
    # margin): both methods keep every iterate's QFT part inside the bounds by the same projection
    tr, P = _problem(duration_s, n_plants, n_wind, qft_start="auto")
    fs = tr.train_batches(P, 0)[0]
    test = [tr.fl.draw(P.study, fs.geo, n_plants, n_wind, tr.fl.sub_seed(P.tcfg.seed_test, 0))]
    g = tr.grad_fn(P, fs.geo)
    f = tr.eval_fn(P, fs.geo)
    args = tr.case_args(fs)
    test_loss = lambda th: float(f(P.template.stack(th), *tr.case_args(test[0]))[0])  # noqa: E731
    train_loss = lambda th: float(f(P.template.stack(th), *args)[0])                    # noqa: E731
    th0 = P.theta0
    jax.block_until_ready(g(th0, *args))          # compile both outside the budget
    l0 = train_loss(th0)
    out = {"train_loss_start": l0, "test_loss_start": test_loss(th0), "budget_s": budget_s}
    opt = tr.optimizer(replace(P.tcfg, steps=10_000))
    th, s = th0, opt.init(th0)
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < budget_s:
        (v, _), gr = g(th, *args)
        u, s = opt.update(gr, s, th)
        th, _ = tr.projected_update(P, th, optax.apply_updates(th, u))
        n += 1
    out["gradient"] = {"steps": n, "train_loss": train_loss(th), "test_loss": test_loss(th),
                       "min_qft_margin_db": P.constraint.min_margin_db(P.template.qft_theta(th))}
    x0 = pm.flat(th0)
    es = cma.CMAEvolutionStrategy(x0, 0.1, {"seed": 1, "verbose": -9})
    t0, n = time.perf_counter(), 0
    best = (l0, th0)
    while time.perf_counter() - t0 < budget_s:
        xs = es.ask()
        fx = []
        for x in xs:          # each candidate flown at its projection inside the QFT bounds
            thx, _ = tr.projected_update(P, th0, pm.unflat(np.asarray(x), th0))
            fx.append(train_loss(thx))
            n += 1
            if fx[-1] < best[0]:
                best = (fx[-1], thx)
        es.tell(xs, fx)
    thc = best[1]
    out["cma_es"] = {"evaluations": n, "generations": es.countiter, "popsize": es.popsize,
                     "train_loss": best[0], "test_loss": test_loss(thc), "dimension": int(x0.size),
                     "min_qft_margin_db": P.constraint.min_margin_db(P.template.qft_theta(thc))}
    out["gradients_win"] = out["gradient"]["test_loss"] < out["cma_es"]["test_loss"]
    return out


def run(quick: bool = False) -> dict:
    sizes = [8, 32] if quick else [256, 1024]
    dur = 5.0 if quick else 30.0
    steps = []
    for n in sizes:
        r = subprocess.run([sys.executable, "-m", "experiments.benchmarks.joint_tuning", "--worker", str(n), str(dur)],
                           capture_output=True, text=True)
        lines = [l for l in r.stdout.splitlines() if l.startswith("{")]
        steps.append(json.loads(lines[-1]) if lines else {"samples": n, "error": r.stderr[-2000:]})
    cmp_ = _compare(dur if quick else 10.0, 2 if quick else 4, 2, 60.0 if quick else 300.0)
    summary = "; ".join(f"{s.get('samples')}x{dur:g}s step {s.get('gradient_step_s', float('nan')):.2f}s "
                        f"ratio {s.get('gradient_forward_ratio', float('nan')):.1f} rss {s.get('peak_rss_mib', float('nan')):.0f}MiB"
                        for s in steps)
    summary += (f"; test loss grad {cmp_['gradient']['test_loss']:.4g} vs CMA-ES {cmp_['cma_es']['test_loss']:.4g} "
                f"(start {cmp_['test_loss_start']:.4g})")
    return {"step": steps, "gradient_vs_cma_es": cmp_, "summary": summary,
            "note": "CPU only (2 shared cores); see load_avg. Peak RSS of a fresh process per size. "
                    "The CMA-ES comparison uses one fixed training set (square window) and test "
                    "flights from the test seed, same loss, same wall budget, compile excluded; "
                    "both keep every iterate inside the QFT bounds (the same projection)."}


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        print(json.dumps(_worker(int(sys.argv[2]), float(sys.argv[3]))))
    else:
        print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
