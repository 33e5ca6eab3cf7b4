"""Fuzzy position controller inference: qftjax's exact closed-form Mamdani centroid (jit + vmap)
against scikit-fuzzy's sampled centroid (1001-point output universe, one input at a time, the
usual way of using it), timed in the same run, with the accuracy of each against a dense
reference."""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.fuzzy import make_controller

NAME = "fuzzy_inference"


def _skfuzzy_controller(ctrl, n_out):
    from qftjax.optional import import_optional
    fz = import_optional("skfuzzy", "the fuzzy_inference benchmark's baseline (scikit-fuzzy)")

    def mfs(bp, grid):
        bp = np.asarray(bp)
        out = [fz.trapmf(grid, [grid[0] - 1, grid[0] - 1, bp[0], bp[1]])]
        out += [fz.trimf(grid, [bp[i - 1], bp[i], bp[i + 1]]) for i in range(1, 4)]
        out.append(fz.trapmf(grid, [bp[3], bp[4], grid[-1] + 1, grid[-1] + 1]))
        return out
    ug = np.linspace(-1.0, 1.0, 401)
    uo = np.linspace(-1.0, 1.0, n_out)
    me, mr, mo = mfs(ctrl.err_bp, ug), mfs(ctrl.rate_bp, ug), mfs(ctrl.out_bp, uo)
    rules = np.asarray(ctrl.rules) + 2
    ge, gr = float(ctrl.err_gain), float(ctrl.rate_gain)

    def evaluate(e, r):
        xe, xr = np.clip(ge * e, -1, 1), np.clip(gr * r, -1, 1)
        fe = [fz.interp_membership(ug, m, xe) for m in me]
        fr = [fz.interp_membership(ug, m, xr) for m in mr]
        agg = np.zeros_like(uo)
        for i in range(5):
            for j in range(5):
                agg = np.fmax(agg, np.fmin(min(fe[i], fr[j]), mo[rules[i, j]]))
        return fz.defuzz(uo, agg, "centroid")
    return evaluate


def run(quick: bool = False) -> dict:
    n_jax = 20_000 if quick else 200_000
    n_sk = 200 if quick else 2000
    ctrl = make_controller(err_gain=0.25, rate_gain=0.5)        # x-axis [RECON] universes
    rng = np.random.default_rng(0)
    e = rng.uniform(-4, 4, n_jax)
    r = rng.uniform(-2, 2, n_jax)
    out = {"n_inputs_qftjax": n_jax, "n_inputs_skfuzzy": n_sk,
           "device": jax.devices()[0].device_kind}
    for name, dtype in (("float64", jnp.float64), ("float32", jnp.float32)):
        c = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), ctrl)
        f = jax.jit(jax.vmap(c.normalised))
        ej, rj = jnp.asarray(e, dtype), jnp.asarray(r, dtype)
        f(ej, rj).block_until_ready()
        reps = []
        for _ in range(3):
            t0 = time.perf_counter()
            f(ej, rj).block_until_ready()
            reps.append(time.perf_counter() - t0)
        out[f"qftjax_{name}_us_per_eval"] = min(reps) / n_jax * 1e6
    y_exact = np.asarray(jax.jit(jax.vmap(ctrl.normalised))(jnp.asarray(e[:n_sk]),
                                                            jnp.asarray(r[:n_sk])))
    sk = _skfuzzy_controller(ctrl, 1001)
    t0 = time.perf_counter()
    y_sk = np.array([sk(a, b) for a, b in zip(e[:n_sk], r[:n_sk])])
    out["skfuzzy_1001pt_us_per_eval"] = (time.perf_counter() - t0) / n_sk * 1e6
    fine = _skfuzzy_controller(ctrl, 40001)
    n_ref = 50 if quick else 200
    y_ref = np.array([fine(a, b) for a, b in zip(e[:n_ref], r[:n_ref])])
    out["max_abs_err_qftjax_vs_skfuzzy40001_normalised"] = float(np.max(np.abs(y_exact[:n_ref] - y_ref)))
    out["max_abs_err_skfuzzy1001_vs_skfuzzy40001_normalised"] = float(np.max(np.abs(y_sk[:n_ref] - y_ref)))
    out["speedup_float64"] = out["skfuzzy_1001pt_us_per_eval"] / out["qftjax_float64_us_per_eval"]
    out["speedup_float32"] = out["skfuzzy_1001pt_us_per_eval"] / out["qftjax_float32_us_per_eval"]
    out["summary"] = (f"exact centroid {out['qftjax_float64_us_per_eval']:.2f} us/eval (f64), "
                      f"{out['qftjax_float32_us_per_eval']:.2f} (f32) vs skfuzzy "
                      f"{out['skfuzzy_1001pt_us_per_eval']:.0f} us/eval: x{out['speedup_float64']:.0f}")
    return out
