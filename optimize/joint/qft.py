"""The QFT side of the joint problem: the attitude design's start, its bounds as constraints
(the signed bound distances, dense-grid specs and nominal stability of ``optimize.constraints``,
continuous and sampled loop), the projection that keeps every joint-tuning iterate inside them,
and the classical verifier's verdict."""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import minimize

from optimize.constraints import build_problem
from optimize.qft_tuner import template_samples
from optimize.structures import PAPER_CONTROLLER, Structure
from qftjax.verify import verify


def verify_design(study, controller, prefilter, samples) -> dict:
    """The classical verifier (continuous, and the flown sampled loop ``study.loop``) as JSON."""
    cfg = study.problem
    vc = cfg.verification
    return verify(cfg.plant, controller, prefilter, list(cfg.specs), template_samples=samples,
                  design_omegas=cfg.frequencies_rad_s, n_random=vc.n_random, seed=vc.seed,
                  n_freq=vc.n_frequencies, step_time_s=vc.step_time_s, loop=study.loop).to_json()


def summary(ver: dict) -> dict:
    """Short verdict: passed, continuous and sampled-loop verdicts, worst margins."""
    parts = [ver] + ([ver["discrete"]] if ver.get("discrete") else [])
    out: dict[str, Any] = {"passed": bool(ver["passed"] and all(p["passed"] for p in parts))}
    for p in parts:
        out[p["loop"]] = {"passed": bool(p["passed"]),
                          "worst_margin_db": {s["name"]: s["worst_margin_db"] for s in p["specs"]},
                          "all_stable": bool(p["stability"]["all_stable"]),
                          "step_envelope": (None if not p.get("step_envelope")
                                            else bool(p["step_envelope"].get("passed", True)))}
    return out


def start_design(study, how: str, samples, progress: bool = False):
    """(controller, prefilter, note, verdict) the tuning starts from: the config's [design] if
    the verifier passes it (``how`` = auto/config), else the QFT tuner's verified design."""
    cfg = study.problem
    if how in ("auto", "config"):
        ver = verify_design(study, cfg.controller, cfg.prefilter, samples)
        if ver["passed"] or how == "config":
            return cfg.controller, cfg.prefilter, "config [design]", summary(ver)
    from optimize.qft_tuner import tune_config
    t0 = time.perf_counter()
    res = tune_config(cfg, progress=progress)
    note = f"QFT tuner ([design.tune], {time.perf_counter() - t0:.0f} s): the [design] hand design fails the verifier"
    ver = verify_design(study, res.controller, res.prefilter, samples)
    return res.controller, res.prefilter, note, summary(ver)


@dataclass
class QFTConstraint:
    """The QFT bounds as constraints on θ_qft = [controller θ, prefilter θ]:
    ``margins(θ)`` = signed bound distance − requirement (dB; ≥ 0: every bound of the continuous
    and the sampled loop holds); the projection asks each entry for its requirement plus ``extra``
    (``margin_db`` where the band leaves room for it: the tracking band closes at DC, so entries
    with a reduced requirement get less or none)."""

    problem: Any
    required_raw: np.ndarray      # the tuner's requirement per entry (dB)
    extra: np.ndarray             # the extra margin asked of each entry by the projection (dB)
    lo: np.ndarray                # box on θ_qft (the [design.tune] structure's bounds)
    hi: np.ndarray

    @classmethod
    def build(cls, study, controller_structure: Structure, prefilter_structure: Structure, samples,
              margin_db: float) -> "QFTConstraint":
        cfg = study.problem
        pr = build_problem(controller_structure, cfg.plant, list(cfg.specs), samples,
                           cfg.frequencies_rad_s, study.loop, 120, prefilter=prefilter_structure,
                           tracking_margin_db=0.0)     # the tracking band itself (the verifier's)
        req = np.asarray(pr.required, float)
        full = req >= np.max(req) - 1e-12
        extra = np.where(full, margin_db, 0.0)
        # inside the tracking band TL <= |T| <= TU a point has at most half the band's width (dB)
        # of margin: the extra margin asked there is at most a quarter of the width
        from qftjax.linear.freqresp import freqresp_np
        for spec in cfg.specs:
            if spec.kind != "tracking":
                continue
            rows = [i for i, (_, kind, name, _) in enumerate(pr.labels) if kind == "dense" and name == spec.name]
            w = np.asarray([pr.labels[i][3] for i in rows], float)
            width = 20 * np.log10(np.abs(freqresp_np(spec.upper, w)) / np.abs(freqresp_np(spec.lower, w)))
            extra[rows] = np.minimum(extra[rows], np.maximum(0.25 * width, 0.0))
        root = (cfg.tune or {}).get("min_root_rad_s")
        lc, hc = controller_structure.bounds(root)
        lp, hp = prefilter_structure.bounds(root)
        return cls(pr, req, extra, np.concatenate([lc, lp]), np.concatenate([hc, hp]))

    def raw_margins(self, th):
        return self.problem.constraint_fn()(th, self.problem.data) - jnp.asarray(self.required_raw)

    def margins(self, th):
        """g(θ) = margins − requirement − extra (≥ 0: what the projection keeps)."""
        return self.raw_margins(th) - jnp.asarray(self.extra)

    def kept_at(self, th) -> "QFTConstraint":
        """This constraint with the extra margin lowered, entry by entry, to what θ has (never
        below 0: the requirement itself stays), so that θ is feasible when it meets every
        requirement. The start design gets this where it cannot reach the extra margin (e.g. a
        loop bound of a controller that ``[tuning] qft = "prefilter"`` keeps): every iterate then
        keeps at least the start's margin there."""
        raw = np.asarray(_margin_fns(self)[0](jnp.asarray(th, jnp.float64))) + self.extra
        extra = np.clip(np.minimum(self.extra, raw - 1e-7), 0.0, None)
        if np.array_equal(extra, self.extra):
            return self
        return replace(self, extra=extra)

    def min_margin_db(self, th) -> float:
        """Smallest bound margin minus its requirement (dB; ≥ 0: every bound holds)."""
        g = np.asarray(_margin_fns(self)[0](jnp.asarray(th, jnp.float64)))
        return float(np.min(g + self.extra))

    def project(self, target, feasible, free=None, maxiter: int = 80) -> tuple[np.ndarray, dict]:
        """The point of {g(θ) ≥ 0, lo ≤ θ ≤ hi} nearest ``target`` (Euclidean in θ, only the
        entries ``free`` (bool mask) move; the others stay at ``feasible``'s): SLSQP on the
        constraints within 6 dB of active, with exact JAX Jacobians. ``feasible`` is a point that
        satisfies g ≥ 0 (the previous iterate); when SLSQP does not end feasible, the largest
        step from ``feasible`` towards ``target`` that stays feasible is taken (bisection), so
        the result always satisfies g ≥ 0 when ``feasible`` does (SLSQP is asked for g ≥ 1e-8 dB,
        so that its end point is feasible, not a rounding error short). Returns (θ, record)."""
        gfun, gjac = _margin_fns(self)
        x_f = np.asarray(feasible, np.float64)
        free = np.ones(x_f.size, bool) if free is None else np.asarray(free, bool)
        y = np.where(free, np.clip(np.asarray(target, np.float64), self.lo, self.hi), x_f)
        g_y = np.asarray(gfun(jnp.asarray(y)))
        rec: dict = {"method": "none"}
        if np.min(g_y) >= 0.0:
            return y, dict(rec, min_margin_db=float(np.min(g_y + self.extra)))
        idx = np.flatnonzero(free)
        act = np.flatnonzero(~np.isfinite(g_y) | (g_y < 6.0))

        def full(z):
            x = x_f.copy()
            x[idx] = z
            return x
        cache: dict = {}

        def cons(z):
            k = z.tobytes()
            if k not in cache:
                cache.clear()
                cache[k] = np.asarray(gfun(jnp.asarray(full(z))))[act]
            return cache[k]
        jcache: dict = {}

        def cjac(z):
            k = z.tobytes()
            if k not in jcache:
                jcache.clear()
                jcache[k] = np.asarray(gjac(jnp.asarray(full(z))))[act][:, idx]
            return jcache[k]
        z0 = y[idx]
        x = None
        try:
            r = minimize(lambda z: 0.5 * float(np.sum((z - z0) ** 2)), x_f[idx], jac=lambda z: z - z0,
                         method="SLSQP", bounds=list(zip(self.lo[idx], self.hi[idx])),
                         constraints=[{"type": "ineq", "fun": lambda z: cons(z) - 1e-8, "jac": cjac}],
                         options={"maxiter": maxiter, "ftol": 1e-12})
            cand = full(np.clip(r.x, self.lo[idx], self.hi[idx]))
            g_c = np.asarray(gfun(jnp.asarray(cand)))
            if np.all(np.isfinite(g_c)) and np.min(g_c) >= 0.0:
                x, rec = cand, {"method": "slsqp", "iterations": int(r.nit)}
        except (ValueError, np.linalg.LinAlgError) as exc:
            rec = {"method": "slsqp failed", "message": f"{type(exc).__name__}: {exc}"}
        if x is None:                       # the largest feasible step from the feasible point
            lo_a, hi_a = 0.0, 1.0
            for _ in range(30):
                a = 0.5 * (lo_a + hi_a)
                if np.min(np.asarray(gfun(jnp.asarray(x_f + a * (y - x_f))))) >= 0.0:
                    lo_a = a
                else:
                    hi_a = a
            x = x_f + lo_a * (y - x_f)
            rec = dict(rec, method=rec["method"] + " -> step", step_fraction=lo_a)
        g_x = np.asarray(gfun(jnp.asarray(x)))
        rec.update(moved=float(np.linalg.norm(x - y)), min_margin_db=float(np.min(g_x + self.extra)))
        return x, rec


_MARGIN_FNS: dict = {}


def _margin_fns(con: QFTConstraint):
    """Jitted g(θ) and its Jacobian (jacfwd: θ_qft has a handful of entries)."""
    key = id(con)
    if key not in _MARGIN_FNS:
        g = con.margins
        _MARGIN_FNS[key] = (jax.jit(lambda th: g(th)), jax.jit(jax.jacfwd(lambda th: g(th))))
    return _MARGIN_FNS[key]


__all__ = ["QFTConstraint", "start_design", "summary", "template_samples",
           "verify_design", "PAPER_CONTROLLER"]
