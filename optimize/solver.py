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


# ------------------------------------------------------------------ the solver loop (members x starts)

@dataclass(frozen=True)
class BatchKernels:
    """The kernels one solver loop (:func:`solve_members`) runs on. ``batched=False``: one
    problem, the :class:`_Kernels` themselves (arrays (B, ...), data as given); ``batched=True``:
    a family of V problems of the same shapes, every kernel vmapped over a leading member axis
    (arrays (V, B, ...), data stacked on axis 0), built by :func:`batch_kernels`."""

    opts: SolverOptions
    constraints: Any
    batched: bool
    vg: Any              # (theta, lam, rho, data) -> ((L, (f, c)), grad)
    adam_init: Any
    lbfgs_init: Any
    adam_step: Any
    lbfgs_step: Any
    keep: Any            # keep_best


def one_problem_kernels(K: _Kernels) -> BatchKernels:
    """The loop's kernels for one problem: exactly the one-problem solver's compiled pieces."""
    return BatchKernels(K.opts, K.constraints, False, K.vg, jax.vmap(K.adam.init), jax.vmap(K.lbfgs.init),
                        K.adam_step, K.lbfgs_step, keep_best)


def batch_kernels(K: _Kernels) -> BatchKernels:
    """The loop's kernels for a family: the one-problem kernels vmapped over the member axis."""
    over = lambda fn: jax.jit(jax.vmap(fn))   # noqa: E731
    return BatchKernels(K.opts, K.constraints, True, over(K.vg), jax.vmap(jax.vmap(K.adam.init)),
                        jax.vmap(jax.vmap(K.lbfgs.init)), over(K.adam_step), over(K.lbfgs_step), over(keep_best))


def _take(tree, ids):
    """Rows ``ids`` of every leaf (the member axis)."""
    ix = jnp.asarray(ids)
    return jax.tree_util.tree_map(lambda x: x[ix], tree)


def _scatter(full, ids, part):
    """``full`` with rows ``ids`` replaced by ``part`` (the first row of a repeated member)."""
    ids = np.asarray(ids)
    first = np.unique(ids, return_index=True)[1]
    ix, rows = jnp.asarray(ids[first]), jnp.asarray(first)
    return jax.tree_util.tree_map(lambda f, x: f.at[ix].set(x[rows]), full, part)


@jax.jit
def _select(active, new, old):
    return jax.tree_util.tree_map(
        lambda a, b: jnp.where(jnp.reshape(active, active.shape + (1,) * (a.ndim - 1)), a, b), new, old)


class _Members:
    """The member bookkeeping of the loop: which rows of the current batch hold which member
    (``ids``; padding rows repeat one), moving the running members to a smaller batch, and
    writing the batch back. With one problem (``batched=False``) there is one member, no member
    axis, and every operation is the identity."""

    def __init__(self, BK: BatchKernels, V: int):
        self.batched, self.V, self.min_batch = BK.batched, V, max(1, V // 8)

    def full(self) -> np.ndarray:
        return np.arange(self.V)

    def take(self, tree, ids):
        return tree if np.array_equal(ids, self.full()) else _take(tree, ids)

    def scatter(self, full, ids, part):
        return part if np.array_equal(ids, self.full()) else _scatter(full, ids, part)

    def select(self, active: np.ndarray, new, old):
        if active.all():
            return new
        if not active.any():
            return old
        return _select(jnp.asarray(active), new, old)

    def rows(self, x) -> np.ndarray:
        """A per-start array as NumPy with its member axis (added with one problem)."""
        a = np.asarray(x)
        return a if self.batched else a[None]

    def batch_ids(self, run) -> np.ndarray:
        """Batch rows for the members ``run``: the members, padded (repeating the first) to a
        power of two of at least V / 8 (at most V): a few compiled sizes."""
        size = min(self.V, max(pow2(len(run)), self.min_batch))
        return np.concatenate([run, np.repeat(run[:1], size - len(run))]).astype(int)

    def rebatch(self, full, ids, Pc, cur, P, run):
        """Move the members ``run`` to a smaller batch when :meth:`batch_ids` gives one: returns
        (every member's state with the batch's rows written back, new batch rows, the batch's
        problem data, the batch's state); unchanged when the batch would not shrink."""
        new = self.batch_ids(run)
        if len(new) >= len(ids):
            return full, ids, Pc, cur
        full = _scatter(full, ids, cur)
        return full, new, {key: _take(v, new) for key, v in P.items()}, _take(full, new)


def pow2(n: int) -> int:
    """The smallest power of two >= n (1 for n <= 1)."""
    return 1 << max(0, int(n - 1).bit_length())


def _active_rows(ids, active):
    """(batch row, member) of the first row of each still-active member in the batch ``ids``."""
    seen = set()
    for row, v in enumerate(ids):
        if active[v] and v not in seen:
            seen.add(v)
            yield row, int(v)


def _adam_loop(BK: BatchKernels, P: dict, theta, best, lam, rho, n: int):
    """``n`` projected Adam steps on the augmented Lagrangian (fresh Adam state)."""
    st = BK.adam_init(theta)
    for _ in range(n):
        (_, (f, c)), g = BK.vg(theta, lam, rho, P["data"])
        theta, st, best = BK.adam_step(theta, g, st, f, c, best, P["lo"], P["hi"], P["req"])
    return theta, best


def _multiplier_update(BK: BatchKernels, P: dict, theta, lam, rho, prev):
    """λ <- max(0, λ - ρ(c-m)); ρ x4 (up to rho_max) where the worst violation did not halve."""
    opts = BK.opts
    (_, (f, c)), _ = BK.vg(theta, lam, rho, P["data"])
    cm = c - opts.margin_db
    lam = jnp.maximum(0.0, lam - rho[..., None] * cm)
    worst = jnp.min(cm, -1)
    rho = jnp.where(worst < jnp.minimum(0.0, 0.5 * prev), jnp.minimum(rho * 4.0, opts.rho_max), rho)
    return lam, rho, worst


def solve_members(BK: BatchKernels, theta0, data, lo, hi, required, progress=None, feasibility=None,
                  short=None):
    """The solver loop, for one problem or a family of V (see :class:`BatchKernels`):

    1. feasibility first (``feasibility``, default True): the quadratic penalty with rho_max and no
       multipliers, i.e. least-squares on the violations with the objective a 1/rho_max
       tie-breaker; each start continues from its best point when that is feasible;
    2. the augmented-Lagrangian outer loop, stopped per member once its best feasible objective is
       stationary (``short``, default False: after one outer iteration);
    3. an L-BFGS polish with the final multipliers from each start's best point, stopped per
       member once its best ``n_polish`` starts are stationary (none for a short solve).

    A member that has stopped is frozen (its updates are computed with the others' but
    discarded), so each member runs exactly the iterations it would run alone; once the running
    members fit a smaller batch (a power of two, at least V / 8) they move to it. Shapes:
    theta0 (V, B, n) (or (B, n)), lo/hi (V, n) (or (n,)), required (V, M) (or (M,)); flags (V,)
    (or scalars). Returns (theta, f, min_margin, [SolverStats] * V) with the inputs' member axis."""
    opts = BK.opts
    theta = as_f64(theta0)
    lead, B = theta.shape[:-2], theta.shape[-2]
    V = int(np.prod(lead)) if BK.batched else 1
    mb = _Members(BK, V)
    lo, hi = as_f64(lo), as_f64(hi)
    theta = jnp.clip(theta, lo[..., None, :], hi[..., None, :])
    M = jax.eval_shape(BK.constraints, theta.reshape((-1,) + theta.shape[-1:])[0],
                       jax.tree_util.tree_map(lambda x: x[0], data) if BK.batched else data).shape[0]
    P = {"data": data, "lo": lo, "hi": hi, "req": as_f64(required)}
    lam = as_f64(np.zeros(lead + (B, M)))
    rho = as_f64(np.full(lead + (B,), opts.rho0))
    # every evaluated iterate is a candidate (Adam and L-BFGS phases alike)
    best = (theta, as_f64(np.full(lead + (B,), np.inf)), as_f64(np.full(lead + (B,), -np.inf)))
    n_adam = np.zeros(V, int)
    feas = np.ones(V, bool) if feasibility is None else np.broadcast_to(np.asarray(feasibility, bool), (V,))
    short = np.zeros(V, bool) if short is None else np.broadcast_to(np.asarray(short, bool), (V,))
    if opts.n_feasibility and feas.any():      # phase 1, in a batch of the members that run it
        ids1 = mb.batch_ids(np.flatnonzero(feas))
        P1 = {key: mb.take(v, ids1) for key, v in P.items()}
        lam1 = mb.take(lam, ids1)
        th1, best1 = _adam_loop(BK, P1, mb.take(theta, ids1), mb.take(best, ids1), lam1,
                                as_f64(np.full(lam1.shape[:-1], opts.rho_max)), opts.n_feasibility)
        th1 = jnp.where((best1[2] >= 0)[..., None], best1[0], th1)
        theta, best = mb.scatter((theta, best), ids1, (th1, best1))
        n_adam[feas] += opts.n_feasibility
    # augmented-Lagrangian outer loop, stationary stop per member
    prev = as_f64(np.full(lead + (B,), -np.inf))
    hist: list[list[float]] = [[] for _ in range(V)]
    active = np.ones(V, bool)
    state = (theta, best, lam, rho, prev)       # of every member (rows of the batch ``ids`` are current)
    ids = mb.full()                             # batch row -> member (padding rows repeat one)
    Pc, cur = P, state
    for k in range(opts.n_outer):
        if not active.any():
            break
        state, ids, Pc, cur = mb.rebatch(state, ids, Pc, cur, P, np.flatnonzero(active))
        theta, best, lam, rho, prev = cur
        th2, best2 = _adam_loop(BK, Pc, theta, best, lam, rho, opts.n_inner)
        lam2, rho2, prev2 = _multiplier_update(BK, Pc, th2, lam, rho, prev)
        cur = mb.select(active[ids], (th2, best2, lam2, rho2, prev2), cur)
        bf, bc = mb.rows(cur[1][1]), mb.rows(cur[1][2])
        for row, v in _active_rows(ids, active):
            h = hist[v]
            h.append(best_feasible(bf[row], bc[row]))
            n_adam[v] += opts.n_inner
            if short[v] or (k + 1 >= opts.min_outer and np.isfinite(h[-1]) and len(h) >= 2
                            and abs(h[-1] - h[-2]) < opts.stop_tol_db):
                active[v] = False
        if progress is not None:
            progress(opts.n_inner, np.asarray(cur[1][1]), np.asarray(cur[1][2]))
    theta, best, lam, rho, prev = mb.scatter(state, ids, cur)
    # L-BFGS polish from each start's best point, in a batch of the members still polishing
    theta_outer, theta = theta, best[0]
    active = ~short
    n_lb = np.zeros(V, int)
    last: list = [None] * V
    lb_full = (theta, BK.lbfgs_init(theta), best)
    ids, Pc, lb_cur = mb.full(), P, lb_full
    for i in range(opts.lbfgs_steps):
        if not active.any():
            break
        run = np.flatnonzero(active)
        lb_full, ids, Pc, lb_cur = mb.rebatch(lb_full, ids, Pc, lb_cur, P, run)
        th_c, st_c, best_c = lb_cur
        (_, (f, c)), g = BK.vg(th_c, *mb.take((lam, rho), ids), Pc["data"])
        th2, st2, best2 = BK.lbfgs_step(th_c, g, st_c, f, c, best_c, Pc["lo"], Pc["hi"], Pc["req"])
        lb_cur = mb.select(active[ids], (th2, st2, best2), lb_cur)
        n_lb[run] += 1
        if i % 5 == 4:
            bf, bc = mb.rows(lb_cur[2][1]), mb.rows(lb_cur[2][2])
            for row, v in _active_rows(ids, active):
                top = np.sort(np.where(bc[row] >= 0, bf[row], np.inf))[:opts.n_polish]
                fin = np.isfinite(top)
                if (last[v] is not None and fin.any() and np.array_equal(fin, np.isfinite(last[v]))
                        and np.max(np.abs(top[fin] - last[v][fin])) < 1e-3):
                    active[v] = False
                else:
                    last[v] = top
    theta, _, best = mb.scatter(lb_full, ids, lb_cur)
    theta = mb.select(short, theta_outer, theta)   # a short solve's last iterate is a candidate too
    (_, (f, c)), _ = BK.vg(theta, lam, rho, data)
    best = BK.keep(best, theta, f, c, P["req"])
    best_th, best_f, best_c = (np.asarray(x) for x in best)
    if progress is not None:
        progress(opts.lbfgs_steps, best_f, best_c)
    stats = [SolverStats(len(h), int(na), int(nl), tuple(None if not np.isfinite(x) else x for x in h))
             for h, na, nl in zip(hist, n_adam, n_lb)]
    return best_th, best_f, best_c, stats


def _solve(K: _Kernels, theta0, data, progress=None, bounds=None, required=None, feasibility: bool = True,
           short: bool = False):
    """See :func:`make_solver`; returns (theta, f, min_margin, SolverStats)."""
    theta = as_f64(theta0)
    n = theta.shape[1]
    lo, hi = (np.full(n, -THETA_CLIP), np.full(n, THETA_CLIP)) if bounds is None else bounds
    M = _n_constraints(K, theta, data)
    req = np.zeros(M) if required is None else required
    th, f, c, stats = solve_members(one_problem_kernels(K), theta, data, lo, hi, req, progress,
                                    feasibility, short)
    return th, f, c, stats[0]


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
