"""Batched constrained minimisation of log k_hf: augmented Lagrangian with optax Adam inner
steps, then an optax L-BFGS polish, for many starts at once (vmap).

For constraints c(θ) >= m the augmented Lagrangian term is
ψ(c, λ, ρ) = -λ(c-m) + ρ(c-m)²/2 when c - m < λ/ρ, else -λ²/(2ρ); after each inner loop
λ <- max(0, λ - ρ(c-m)) and ρ grows while the worst violation does not shrink.

Compilation: one jitted, vmapped ``value_and_grad`` of the Lagrangian serves the evaluation, the
Adam phase and the L-BFGS polish; every array passed to it has a fixed dtype (no weak types), so it
compiles once per problem shape. Early stop: the outer loop ends once the best feasible
objective has been stationary (``stop_tol_db``) for an outer iteration and the leading starts
are feasible.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

THETA_CLIP = 12.0


@dataclass(frozen=True)
class SolverOptions:
    n_outer: int = 8
    n_inner: int = 60
    learning_rate: float = 0.05
    rho0: float = 2.0
    rho_max: float = 1e3
    lbfgs_steps: int = 30
    lbfgs_lr: float = 0.3
    margin_db: float = 0.05
    n_feasibility: int = 40     # phase-1 steps on the violations alone (0: off)
    min_outer: int = 2          # early stop not before this many outer iterations
    stop_tol_db: float = 0.02   # best feasible objective change (dB) that counts as stationary
    n_polish: int = 8           # L-BFGS polish stops once the best n_polish starts are stationary


@dataclass(frozen=True)
class SolverStats:
    """Iteration counts of one ``solve`` call (returned with its result)."""

    outer_iterations: int = 0
    adam_steps: int = 0                         # feasibility phase + every inner loop
    lbfgs_steps: int = 0
    best_feasible_db_per_outer: tuple = ()      # best feasible objective per outer step (None: none)

    def to_dict(self) -> dict:
        return {"outer_iterations": self.outer_iterations, "adam_steps": self.adam_steps,
                "lbfgs_steps": self.lbfgs_steps,
                "best_feasible_db_per_outer": list(self.best_feasible_db_per_outer)}


def _al_term(c, lam, rho):
    active = c < lam / rho
    return jnp.sum(jnp.where(active, -lam * c + 0.5 * rho * c * c, -0.5 * lam * lam / rho))


def as_f64(x):
    """``x`` as a float64 JAX array (no weak type: one compilation per shape)."""
    return jnp.asarray(np.asarray(x, dtype=np.float64))


def keep_best(best, theta, f, c, req):
    """Best point per start so far: feasible (every margin >= its required value) with the
    lowest objective, else least violating."""
    best_th, best_f, best_c = best
    cmin = jnp.min(c - req, -1)
    ok = jnp.isfinite(f) & jnp.isfinite(cmin)
    better = ok & (((cmin >= 0) & ((f < best_f) | (best_c < 0))) | ((best_c < 0) & (cmin > best_c)))
    return (jnp.where(better[:, None], theta, best_th), jnp.where(better, f, best_f),
            jnp.where(better, cmin, best_c))


@dataclass(frozen=True)
class _Kernels:
    """The compiled pieces of one solver: the vmapped Lagrangian value-and-grad and the steps."""

    opts: SolverOptions
    constraints: Any
    vg: Any              # (theta, lam, rho, data) -> ((L, (f, c)), grad), vmapped over starts
    adam: Any
    lbfgs: Any
    adam_step: Any
    lbfgs_step: Any


def compile_kernels(objective, constraints, opts: SolverOptions) -> _Kernels:
    """The jitted pieces of one solver (:class:`_Kernels`): the vmapped Lagrangian
    value-and-grad and the projected Adam and L-BFGS steps (also vmapped over a family by
    :mod:`optimize.family`)."""
    m = opts.margin_db

    def lagr(theta, lam, rho, data):
        c = constraints(theta, data)
        f = objective(theta)
        return f + _al_term(c - m, lam, rho), (f, c)

    vg = jax.jit(jax.vmap(jax.value_and_grad(lagr, has_aux=True), in_axes=(0, 0, 0, None)))
    adam = optax.adam(opts.learning_rate)
    lbfgs = optax.lbfgs(learning_rate=opts.lbfgs_lr, linesearch=None)

    @jax.jit
    def adam_step(theta, g, st, f, c, best, lo, hi, req):
        best = keep_best(best, theta, f, c, req)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        upd, st = jax.vmap(adam.update)(g, st, theta)
        return jnp.clip(theta + upd, lo, hi), st, best

    @jax.jit
    def lbfgs_step(theta, g, st, f, c, best, lo, hi, req):
        best = keep_best(best, theta, f, c, req)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        upd, st = jax.vmap(lbfgs.update)(g, st, theta)
        th = jnp.clip(theta + upd, lo, hi)
        return jnp.where(jnp.isfinite(th), th, theta), st, best

    return _Kernels(opts, constraints, vg, adam, lbfgs, adam_step, lbfgs_step)


@dataclass(frozen=True)
class _Problem:
    """One solve's fixed inputs (float64 JAX arrays): data, box, required margins."""

    data: Any
    lo: jax.Array
    hi: jax.Array
    required: jax.Array     # (M,)


def _n_constraints(K: _Kernels, theta, data) -> int:
    return jax.eval_shape(K.constraints, theta[0], data).shape[0]


def _evaluate(K: _Kernels, theta, data, required=None):
    """(objective, min over constraints of margin - required) per row of theta."""
    theta = as_f64(theta)
    B = theta.shape[0]
    M = _n_constraints(K, theta, data)
    _, (f, c) = K.vg(theta, as_f64(np.zeros((B, M))), as_f64(np.ones(B)), data)[0]
    rq = as_f64(np.zeros(M) if required is None else required)
    return np.asarray(f), np.asarray(jnp.min(c - rq, -1))


def best_feasible(f, cmin) -> float:
    """The lowest objective among the feasible starts (cmin >= 0); inf when none is."""
    return float(np.min(np.where(cmin >= 0, f, np.inf)))


def _adam_loop(K: _Kernels, P: _Problem, theta, best, lam, rho, n: int):
    """``n`` projected Adam steps on the augmented Lagrangian (fresh Adam state)."""
    st = jax.vmap(K.adam.init)(theta)
    for _ in range(n):
        (_, (f, c)), g = K.vg(theta, lam, rho, P.data)
        theta, st, best = K.adam_step(theta, g, st, f, c, best, P.lo, P.hi, P.required)
    return theta, best


def _feasibility_phase(K: _Kernels, P: _Problem, theta, best, lam):
    """Phase 1 (feasibility first): the quadratic penalty with rho_max and no multipliers, i.e.
    least-squares on the violations with the objective a 1/rho_max tie-breaker; each start
    continues from its best point when that is feasible."""
    rf = as_f64(np.full(theta.shape[0], K.opts.rho_max))
    theta, best = _adam_loop(K, P, theta, best, lam, rf, K.opts.n_feasibility)
    return jnp.where((best[2] >= 0)[:, None], best[0], theta), best


def _multiplier_update(K: _Kernels, P: _Problem, theta, lam, rho, prev):
    """λ <- max(0, λ - ρ(c-m)); ρ x4 (up to rho_max) where the worst violation did not halve."""
    opts = K.opts
    (_, (f, c)), _ = K.vg(theta, lam, rho, P.data)
    cm = c - opts.margin_db
    lam = jnp.maximum(0.0, lam - rho[:, None] * cm)
    worst = jnp.min(cm, -1)
    rho = jnp.where(worst < jnp.minimum(0.0, 0.5 * prev), jnp.minimum(rho * 4.0, opts.rho_max), rho)
    return lam, rho, worst


def _outer_phase(K: _Kernels, P: _Problem, theta, best, lam, rho, progress, n_outer: int | None = None):
    """Augmented-Lagrangian outer loop (``n_outer`` iterations at most, default the options');
    stops early once the best feasible objective is stationary. Returns (theta, best, lam, rho,
    best feasible objective per outer step)."""
    opts = K.opts
    prev = as_f64(np.full(theta.shape[0], -np.inf))
    hist = []
    for k in range(opts.n_outer if n_outer is None else n_outer):
        theta, best = _adam_loop(K, P, theta, best, lam, rho, opts.n_inner)
        lam, rho, prev = _multiplier_update(K, P, theta, lam, rho, prev)
        bf, bc = np.asarray(best[1]), np.asarray(best[2])
        hist.append(best_feasible(bf, bc))
        if progress is not None:
            progress(opts.n_inner, bf, bc)
        if (k + 1 >= opts.min_outer and np.isfinite(hist[-1]) and len(hist) >= 2
                and abs(hist[-1] - hist[-2]) < opts.stop_tol_db):
            break
    return theta, best, lam, rho, hist


def _polish(K: _Kernels, P: _Problem, best, lam, rho):
    """L-BFGS polish of the augmented Lagrangian with the final multipliers, from each start's
    best point; stops early when the best n_polish starts' kept objectives are stationary.
    Returns (last iterate, best, steps taken)."""
    opts = K.opts
    theta = best[0]
    st = jax.vmap(K.lbfgs.init)(theta)
    n_lb, last = 0, None
    for i in range(opts.lbfgs_steps):
        (_, (f, c)), g = K.vg(theta, lam, rho, P.data)
        theta, st, best = K.lbfgs_step(theta, g, st, f, c, best, P.lo, P.hi, P.required)
        n_lb += 1
        if i % 5 == 4:
            bf, bc = np.asarray(best[1]), np.asarray(best[2])
            top = np.sort(np.where(bc >= 0, bf, np.inf))[:opts.n_polish]
            fin = np.isfinite(top)
            if (last is not None and fin.any() and np.array_equal(fin, np.isfinite(last))
                    and np.max(np.abs(top[fin] - last[fin])) < 1e-3):
                break
            last = top
    return theta, best, n_lb


def _solve(K: _Kernels, theta0, data, progress=None, bounds=None, required=None, feasibility: bool = True,
           short: bool = False):
    """See :func:`make_solver`; returns (theta, f, min_margin, SolverStats)."""
    opts = K.opts
    theta = as_f64(theta0)
    B, n = theta.shape
    lo, hi = (np.full(n, -THETA_CLIP), np.full(n, THETA_CLIP)) if bounds is None else bounds
    lo, hi = as_f64(lo), as_f64(hi)
    theta = jnp.clip(theta, lo, hi)
    M = _n_constraints(K, theta, data)
    P = _Problem(data, lo, hi, as_f64(np.zeros(M) if required is None else required))
    lam = as_f64(np.zeros((B, M)))
    rho = as_f64(np.full(B, opts.rho0))
    # every evaluated iterate is a candidate (Adam and L-BFGS phases alike)
    best = (theta, as_f64(np.full(B, np.inf)), as_f64(np.full(B, -np.inf)))
    n_adam = 0
    if opts.n_feasibility and feasibility:
        theta, best = _feasibility_phase(K, P, theta, best, lam)
        n_adam += opts.n_feasibility
    theta, best, lam, rho, hist = _outer_phase(K, P, theta, best, lam, rho, progress,
                                               1 if short else None)
    n_adam += opts.n_inner * len(hist)
    theta, best, n_lb = (theta, best, 0) if short else _polish(K, P, best, lam, rho)
    (_, (f, c)), _ = K.vg(theta, lam, rho, P.data)
    best = keep_best(best, theta, f, c, P.required)
    best_th, best_f, best_c = (np.asarray(x) for x in best)
    if progress is not None:
        progress(opts.lbfgs_steps, best_f, best_c)
    stats = SolverStats(len(hist), n_adam, n_lb, tuple(None if not np.isfinite(h) else h for h in hist))
    return best_th, best_f, best_c, stats


def make_solver(objective, constraints, opts: SolverOptions):
    """``objective(theta)``, ``constraints(theta, data)``; returns
    ``solve(theta0 (B, n), data, progress_cb, bounds=None, required=None, feasibility=True) ->
    (theta, f, min_margin, SolverStats)`` (NumPy arrays; ``feasibility=False`` skips phase 1, for
    starts that are already feasible; ``short=True`` stops after one outer iteration
    and skips the L-BFGS phase, for a solve whose best points a local method polishes next) and
    ``evaluate(theta (B, n), data, required=None)
    -> (f, min_margin)``. ``bounds = (lo, hi)`` per theta entry (projected steps; default
    ±THETA_CLIP); ``required`` (M,): margins a point must have to count as feasible (default 0).
    """
    K = compile_kernels(objective, constraints, opts)

    def solve(theta0, data, progress=None, bounds=None, required=None, feasibility=True, short=False):
        return _solve(K, theta0, data, progress, bounds, required, feasibility, short)

    def evaluate(theta, data, required=None):
        return _evaluate(K, theta, data, required)
    return solve, evaluate
