"""Batched constrained minimisation of log k_hf: augmented Lagrangian with optax Adam inner
steps, then an optax L-BFGS polish, for many starts at once (vmap).

For constraints c(θ) >= m the augmented Lagrangian term is
ψ(c, λ, ρ) = -λ(c-m) + ρ(c-m)²/2 when c - m < λ/ρ, else -λ²/(2ρ); after each inner loop
λ <- max(0, λ - ρ(c-m)) and ρ grows while the worst violation does not shrink.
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
    n_outer: int = 5
    n_inner: int = 60
    learning_rate: float = 0.05
    rho0: float = 2.0
    rho_max: float = 1e3
    lbfgs_steps: int = 30
    lbfgs_lr: float = 0.3
    margin_db: float = 0.05


def _al_term(c, lam, rho):
    active = c < lam / rho
    return jnp.sum(jnp.where(active, -lam * c + 0.5 * rho * c * c, -0.5 * lam * lam / rho))


def make_solver(objective, constraints, opts: SolverOptions):
    """``objective(theta)``, ``constraints(theta, data)``; returns
    ``solve(theta0 (B, n), data, progress_cb) -> (theta, f, min_margin)`` (NumPy) and
    ``evaluate(theta (B, n), data) -> (f, min_margin)``.

    One vmapped, jitted ``value_and_grad`` serves the Adam phase, the L-BFGS polish and the
    evaluation (a single compilation); the optimiser updates are small jitted maps.
    """
    m = opts.margin_db

    def lagr(theta, lam, rho, data):
        c = constraints(theta, data)
        f = objective(theta)
        return f + _al_term(c - m, lam, rho), (f, c)

    vg = jax.jit(jax.vmap(jax.value_and_grad(lagr, has_aux=True), in_axes=(0, 0, 0, None)))
    adam = optax.adam(opts.learning_rate)
    lbfgs = optax.lbfgs(learning_rate=opts.lbfgs_lr, linesearch=None)

    @jax.jit
    def adam_step(theta, g, st):
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        upd, st = jax.vmap(adam.update)(g, st, theta)
        return jnp.clip(theta + upd, -THETA_CLIP, THETA_CLIP), st

    @jax.jit
    def lbfgs_step(theta, g, st):
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        upd, st = jax.vmap(lbfgs.update)(g, st, theta)
        th = jnp.clip(theta + upd, -THETA_CLIP, THETA_CLIP)
        return jnp.where(jnp.isfinite(th), th, theta), st

    def evaluate(theta, data):
        theta = jnp.asarray(theta, float)
        B = theta.shape[0]
        M = jax.eval_shape(constraints, theta[0], data).shape[0]
        _, (f, c) = vg(theta, jnp.zeros((B, M)), jnp.ones(B), data)[0]
        return np.asarray(f), np.asarray(jnp.min(c, -1))

    def solve(theta0, data, progress=None):
        theta = jnp.asarray(theta0, float)
        B = theta.shape[0]
        M = jax.eval_shape(constraints, theta[0], data).shape[0]
        lam = jnp.zeros((B, M))
        rho = jnp.full((B,), opts.rho0)
        prev = jnp.full((B,), -jnp.inf)
        for _ in range(opts.n_outer):
            st = jax.vmap(adam.init)(theta)
            for _ in range(opts.n_inner):
                (_, (f, c)), g = vg(theta, lam, rho, data)
                theta, st = adam_step(theta, g, st)
            (_, (f, c)), _ = vg(theta, lam, rho, data)
            cm = c - m
            lam = jnp.maximum(0.0, lam - rho[:, None] * cm)
            worst = jnp.min(cm, -1)
            rho = jnp.where(worst < jnp.minimum(0.0, 0.5 * prev), jnp.minimum(rho * 4.0, opts.rho_max), rho)
            prev = worst
            if progress is not None:
                progress(opts.n_inner, np.asarray(f), np.asarray(jnp.min(c, -1)))
        # L-BFGS polish of the augmented Lagrangian with the final multipliers; keep the best
        # point per start (feasible and lowest objective, else least violating)
        best_th, (best_f, best_c) = theta, (f, jnp.min(c, -1))
        st = jax.vmap(lbfgs.init)(theta)
        for _ in range(opts.lbfgs_steps):
            (_, (f, c)), g = vg(theta, lam, rho, data)
            cmin = jnp.min(c, -1)
            better = ((cmin >= 0) & ((f < best_f) | (best_c < 0))) | ((best_c < 0) & (cmin > best_c))
            best_th = jnp.where(better[:, None], theta, best_th)
            best_f, best_c = jnp.where(better, f, best_f), jnp.where(better, cmin, best_c)
            theta, st = lbfgs_step(theta, g, st)
        if progress is not None:
            progress(opts.lbfgs_steps, np.asarray(best_f), np.asarray(best_c))
        return np.asarray(best_th), np.asarray(best_f), np.asarray(best_c)

    return solve, evaluate
