"""The QFT side of the joint problem: the attitude design's start, its bounds constraint (an
augmented Lagrangian on the signed bound distances, dense-grid specs and nominal stability of
``optimize.constraints``, continuous and sampled loop) and the classical verifier's verdict."""
from __future__ import annotations

import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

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
    out = {"passed": bool(ver["passed"] and all(p["passed"] for p in parts))}
    for p in parts:
        out[p["loop"]] = {"passed": bool(p["passed"]),
                          "worst_margin_db": {s["name"]: s["worst_margin_db"] for s in p["specs"]},
                          "all_stable": bool(p["stability"]["all_stable"]),
                          "step_envelope": None if not p.get("step_envelope") else bool(p["step_envelope"].get("passed", True))}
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
    """g(θ_qft) = margins − required − margin ≥ 0 (dB) and its augmented Lagrangian term
    Σ (max(0, λ − μ g)² − λ²)/(2μ); multipliers updated with :meth:`update`."""

    problem: object
    required: np.ndarray
    mu: float

    @classmethod
    def build(cls, study, controller_structure: Structure, prefilter_structure: Structure, samples,
              margin_db: float, mu: float) -> "QFTConstraint":
        cfg = study.problem
        pr = build_problem(controller_structure, cfg.plant, list(cfg.specs), samples,
                           cfg.frequencies_rad_s, study.loop, 120, prefilter=prefilter_structure)
        return cls(pr, np.asarray(pr.required, float) + margin_db, mu)

    def margins(self, th):
        return self.problem.constraint_fn()(th, self.problem.data) - jnp.asarray(self.required)

    def penalty(self, th, lam):
        g = self.margins(th)
        return jnp.sum(jnp.maximum(0.0, lam - self.mu * g) ** 2 - lam ** 2) / (2.0 * self.mu)

    def update(self, th, lam):
        return np.maximum(0.0, np.asarray(lam) - self.mu * np.asarray(self.margins(th)))


_JIT: dict = {}


def penalty_and_grad(con: QFTConstraint):
    """Jitted (θ_qft, λ) -> (penalty, d penalty/dθ, margins)."""
    key = id(con)
    if key not in _JIT:
        def f(th, lam):
            (p, g), dp = jax.value_and_grad(lambda t: (con.penalty(t, lam), con.margins(t)),
                                            has_aux=True)(th)
            return p, dp, g
        _JIT[key] = jax.jit(f)
    return _JIT[key]


__all__ = ["QFTConstraint", "penalty_and_grad", "start_design", "summary", "template_samples",
           "verify_design", "PAPER_CONTROLLER"]
