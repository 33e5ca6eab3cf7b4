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


def _al_term(c, lam, rho):
    active = c < lam / rho
    return jnp.sum(jnp.where(active, -lam * c + 0.5 * rho * c * c, -0.5 * lam * lam / rho))


def _f64(x):
    return jnp.asarray(np.asarray(x, dtype=np.float64))


def make_solver(objective, constraints, opts: SolverOptions):
    """``objective(theta)``, ``constraints(theta, data)``; returns
    ``solve(theta0 (B, n), data, progress_cb) -> (theta, f, min_margin)`` (NumPy) and
    ``evaluate(theta (B, n), data) -> (f, min_margin)``.
    ``solve.last_stats`` holds the iteration counts of the last call.
    """
    m = opts.margin_db

    def lagr(theta, lam, rho, data):
        c = constraints(theta, data)
        f = objective(theta)
        return f + _al_term(c - m, lam, rho), (f, c)

    vg = jax.jit(jax.vmap(jax.value_and_grad(lagr, has_aux=True), in_axes=(0, 0, 0, None)))
    adam = optax.adam(opts.learning_rate)
    lbfgs = optax.lbfgs(learning_rate=opts.lbfgs_lr, linesearch=None)

    def keep(best, theta, f, c, req):
        """Best point per start so far: feasible (every margin >= its required value) with the
        lowest objective, else least violating."""
        best_th, best_f, best_c = best
        cmin = jnp.min(c - req, -1)
        ok = jnp.isfinite(f) & jnp.isfinite(cmin)
        better = ok & (((cmin >= 0) & ((f < best_f) | (best_c < 0))) | ((best_c < 0) & (cmin > best_c)))
        return (jnp.where(better[:, None], theta, best_th), jnp.where(better, f, best_f),
                jnp.where(better, cmin, best_c))

    @jax.jit
    def adam_step(theta, g, st, f, c, best, lo, hi, req):
        best = keep(best, theta, f, c, req)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        upd, st = jax.vmap(adam.update)(g, st, theta)
        return jnp.clip(theta + upd, lo, hi), st, best

    @jax.jit
    def lbfgs_step(theta, g, st, f, c, best, lo, hi, req):
        best = keep(best, theta, f, c, req)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        upd, st = jax.vmap(lbfgs.update)(g, st, theta)
        th = jnp.clip(theta + upd, lo, hi)
        return jnp.where(jnp.isfinite(th), th, theta), st, best

    def n_constraints(theta, data):
        return jax.eval_shape(constraints, theta[0], data).shape[0]

    def evaluate(theta, data, required=None):
        """(objective, min over constraints of margin - required) per row of theta."""
        theta = _f64(theta)
        B = theta.shape[0]
        M = n_constraints(theta, data)
        _, (f, c) = vg(theta, _f64(np.zeros((B, M))), _f64(np.ones(B)), data)[0]
        rq = _f64(np.zeros(M) if required is None else required)
        return np.asarray(f), np.asarray(jnp.min(c - rq, -1))

    def best_feasible(f, cmin):
        ok = cmin >= 0
        return float(np.min(np.where(ok, f, np.inf)))

    def solve(theta0, data, progress=None, bounds=None, required=None):
        """``bounds = (lo, hi)`` per theta entry (projected steps); default ±THETA_CLIP.
        ``required`` (M,): margins a point must have to count as feasible (default 0)."""
        theta = _f64(theta0)
        B = theta.shape[0]
        n = theta.shape[1]
        lo, hi = (np.full(n, -THETA_CLIP), np.full(n, THETA_CLIP)) if bounds is None else bounds
        lo, hi = _f64(lo), _f64(hi)
        theta = jnp.clip(theta, lo, hi)
        M = n_constraints(theta, data)
        rq = _f64(np.zeros(M) if required is None else required)
        lam = _f64(np.zeros((B, M)))
        rho = _f64(np.full(B, opts.rho0))
        prev = _f64(np.full(B, -np.inf))
        # every evaluated iterate is a candidate (Adam and L-BFGS phases alike)
        best = (theta, _f64(np.full(B, np.inf)), _f64(np.full(B, -np.inf)))
        hist, n_adam = [], 0
        if opts.n_feasibility:
            # phase 1 (feasibility first): the quadratic penalty with rho_max and no multipliers,
            # i.e. least-squares on the violations with the objective a 1/rho_max tie-breaker
            rf = _f64(np.full(B, opts.rho_max))
            st = jax.vmap(adam.init)(theta)
            for _ in range(opts.n_feasibility):
                (_, (f, c)), g = vg(theta, lam, rf, data)
                theta, st, best = adam_step(theta, g, st, f, c, best, lo, hi, rq)
            n_adam += opts.n_feasibility
            theta = jnp.where((best[2] >= 0)[:, None], best[0], theta)
        for k in range(opts.n_outer):
            st = jax.vmap(adam.init)(theta)
            for _ in range(opts.n_inner):
                (_, (f, c)), g = vg(theta, lam, rho, data)
                theta, st, best = adam_step(theta, g, st, f, c, best, lo, hi, rq)
            n_adam += opts.n_inner
            (_, (f, c)), _ = vg(theta, lam, rho, data)
            cm = c - m
            lam = jnp.maximum(0.0, lam - rho[:, None] * cm)
            worst = jnp.min(cm, -1)
            rho = jnp.where(worst < jnp.minimum(0.0, 0.5 * prev), jnp.minimum(rho * 4.0, opts.rho_max), rho)
            prev = worst
            bf, bc = np.asarray(best[1]), np.asarray(best[2])
            hist.append(best_feasible(bf, bc))
            if progress is not None:
                progress(opts.n_inner, bf, bc)
            if (k + 1 >= opts.min_outer and np.isfinite(hist[-1]) and len(hist) >= 2
                    and abs(hist[-1] - hist[-2]) < opts.stop_tol_db):
                break
        # L-BFGS polish of the augmented Lagrangian with the final multipliers, from each start's
        # best point; stops early when the best n_polish starts' kept objectives are stationary.
        theta = best[0]
        st = jax.vmap(lbfgs.init)(theta)
        n_lb, last = 0, None
        for i in range(opts.lbfgs_steps):
            (_, (f, c)), g = vg(theta, lam, rho, data)
            theta, st, best = lbfgs_step(theta, g, st, f, c, best, lo, hi, rq)
            n_lb += 1
            if i % 5 == 4:
                bf, bc = np.asarray(best[1]), np.asarray(best[2])
                top = np.sort(np.where(bc >= 0, bf, np.inf))[:opts.n_polish]
                fin = np.isfinite(top)
                if (last is not None and fin.any() and np.array_equal(fin, np.isfinite(last))
                        and np.max(np.abs(top[fin] - last[fin])) < 1e-3):
                    break
                last = top
        (_, (f, c)), _ = vg(theta, lam, rho, data)
        best = keep(best, theta, f, c, rq)
        best_th, best_f, best_c = (np.asarray(x) for x in best)
        if progress is not None:
            progress(opts.lbfgs_steps, best_f, best_c)
        solve.last_stats = {"outer_iterations": len(hist), "adam_steps": n_adam, "lbfgs_steps": n_lb,
                            "best_feasible_db_per_outer": [None if not np.isfinite(h) else h for h in hist]}
        return best_th, best_f, best_c

    solve.last_stats = {}
    return solve, evaluate
