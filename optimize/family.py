"""Family tuning: the multi-start search of many design problems of the same shapes in one
vectorised solver (vmap over family × starts).

``tune_family(members)`` tunes every member exactly as :func:`optimize.qft_tuner.tune` does,
round by round, but each round's search stage (the expensive gradient multi-start solve of
:mod:`optimize.solver`) runs for every member at once: the problem data (templates, bounds,
dense responses), search boxes, required margins and starts of all members are stacked on a
leading *family* axis, and the one solver loop (:func:`optimize.solver.solve_members`, the same
loop a single problem runs) drives the same kernels vmapped over (members, starts). XLA may
round a vmapped batch differently from the one-member kernels (seen on CPU for some batch sizes
and problems), and the multi-start non-convex search can turn that round-off into another local
optimum of similar HF gain: see the benchmark ``experiments/benchmarks/sweep_family.py``. The
other stages (the Sobol screen, the SLSQP polish, prefilter fit, worst-case search, classical
verification, template augmentation) run member by member with the tuner's own functions; with
the polish on they are most of a member's time. On CPU the vmapped solve costs more per member
than the one-member solver (which already batches its starts), so ``qftjax sweep --mode auto``
tunes one by one there.

Equivalence with one-by-one tuning: every member runs exactly the iterations it would run
alone — the solver's early stops (outer loop, L-BFGS polish) are decided per member, and a
member that has stopped is frozen (its updates are computed with the others' but discarded) —
so the designs agree with :func:`~optimize.qft_tuner.tune` up to floating-point round-off of the
batched kernels, and the verdicts are the same classical verifier's. Once at most half of a
batch is still in the outer loop, the running members move to a smaller batch (a power of two,
at least 1/8 of the first), so stopped members stop costing compute.

Members whose round-1 problems do not share the solver's shapes (another structure, number of
starts, design frequencies, template size bucket, sampled loop ...) are grouped by shape; a
member alone in its group is tuned one by one (:func:`~optimize.qft_tuner.tune`'s own solver),
and its result says so (``FamilyMember.mode``). In later rounds the members still running are
batched again (a round whose template grows past the size bucket regroups by shape); the
family axis is padded to a power of two (repeating a member, its results dropped) so a
handful of compilations serve every round (and, on CPU, the batched kernels have then given
bitwise the one-member solver's numbers in every case tried; other batch sizes may round
differently, which in a multi-start non-convex search can change the design found).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from optimize.constraints import constraint_fn
from optimize.solver import BatchKernels, SolverOptions, as_f64, batch_kernels, compile_kernels, pow2, solve_members
from qftjax.errors import QFTInputError

__all__ = ["BATCHINGS", "FamilyMember", "make_family_solver", "plan_modes", "tune_family"]


# ---------------------------------------------------------------------------- the family solver

BATCHINGS = ("auto", "vmap")


def _batching(batching: str | None) -> str:
    """How a family solve runs over its members: "vmap" (the kernels vmapped over the family;
    "auto", the default, is "vmap")."""
    b = batching or "auto"
    if b not in BATCHINGS:
        raise QFTInputError("batching", b, f"one of {list(BATCHINGS)}")
    return "vmap"


def make_family_solver(objective, constraints, opts: SolverOptions, batching: str | None = None):
    """``solve(theta0 (V, B, n), data (stacked, leading V), lo (V, n), hi (V, n), required (V, M),
    progress=None, feasibility=None, short=None) -> (theta (V,B,n), f (V,B), min_margin (V,B),
    [SolverStats] * V)`` (the flags per member, as ``make_solver``'s) and
    ``evaluate(theta (V,B,n), data, required (V,M)) -> (f, min_margin)``: member v's result is
    :func:`optimize.solver.make_solver`'s ``solve(theta0[v], data[v], bounds=(lo[v], hi[v]),
    required=required[v])``: the same loop (:func:`optimize.solver.solve_members`) on the same
    kernels vmapped over the members, with the same iterations and early stops."""
    _batching(batching)
    BK = batch_kernels(compile_kernels(objective, constraints, opts))

    def solve(theta0, data, lo, hi, required, progress=None, feasibility=None, short=None):
        return solve_members(BK, theta0, data, lo, hi, required, progress, feasibility, short)

    def evaluate(theta, data, required):
        return _evaluate_family(BK, theta, data, required)
    return solve, evaluate


def _evaluate_family(BK: BatchKernels, theta, data, required):
    theta = as_f64(theta)
    V, B = theta.shape[:2]
    M = jax.eval_shape(BK.constraints, theta[0, 0], jax.tree_util.tree_map(lambda x: x[0], data)).shape[0]
    _, (f, c) = BK.vg(theta, as_f64(np.zeros((V, B, M))), as_f64(np.ones((V, B))), data)[0]
    return np.asarray(f), np.asarray(jnp.min(c - as_f64(required)[:, None, :], -1))


_FAMILY_SOLVERS: dict = {}


def family_solver(structure, pf, opts: SolverOptions, batching: str | None = None):
    """The (cached) family solver of a structure (+ prefilter): objective 20·log10 k_hf and the
    tuner's constraint function, as :func:`optimize.qft_tuner.setup_tuning` builds them."""
    key = (structure, pf, opts, _batching(batching))
    if key not in _FAMILY_SOLVERS:
        nC = structure.n_params
        objective = lambda th: 20.0 * jnp.log10(structure.hf_gain(th[:nC]))  # noqa: E731
        _FAMILY_SOLVERS[key] = make_family_solver(objective, constraint_fn(structure, pf), opts, key[-1])
    return _FAMILY_SOLVERS[key]


# ---------------------------------------------------------------------------- family tuning

@dataclass
class FamilyMember:
    """One design problem of a family (the arguments of :func:`optimize.qft_tuner.tune`)."""

    plant: Any
    specs: list
    design_omegas: Any
    structure: Any
    options: Any                      # optimize.qft_tuner.TuneOptions
    reference: tuple | None = None
    initial_samples: dict | None = None
    mode: str = field(default="", init=False)   # set by tune_family: "vectorised" | "sequential"


def _signature(S, problem) -> tuple:
    """What must agree for two round problems to share one family solve."""
    leaves, tree = jax.tree_util.tree_flatten(problem.data)
    return (S.structure, S.pf, S.options.solver, np.shape(S.seeds), np.shape(problem.required), tree,
            tuple((np.shape(x), jnp.result_type(x)) for x in leaves))


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def plan_modes(members, min_group: int = 2) -> list:
    """The mode :func:`tune_family` gives each member: "vectorised" when its round-1 problem
    shares its shapes with at least ``min_group - 1`` other members, else "sequential" (a resumed
    sweep plans with every member of the chunk, finished ones included, so a member keeps its
    mode)."""
    from optimize import qft_tuner as qt
    sigs = []
    for m in members:
        o = m.options
        samples = (m.initial_samples if m.initial_samples is not None
                   else qt.template_samples(m.plant, o.n_sobol, o.seed))
        S = qt.setup_tuning(m.plant, m.specs, m.design_omegas, m.structure, o, m.reference)
        sigs.append(_signature(S, qt.round_problem(S, qt.TuneState(samples, S.seeds))[0]))
    return ["vectorised" if sum(t == s for t in sigs) >= min_group else "sequential" for s in sigs]


def tune_family(members, progress: bool = True, verify_result: bool = True, on_done=None,
                min_group: int = 2, modes: list | None = None, batching: str | None = None) -> list:
    """Tune every member (list of :class:`FamilyMember`); returns their
    :class:`~optimize.qft_tuner.TuneResult` in order. ``on_done(i, result)`` is called as soon as
    member i has finished its last round (for checkpoints). Members whose round-1 problem shares
    its shapes with fewer than ``min_group - 1`` others are tuned one by one, unless ``modes``
    (per member, see :func:`plan_modes`) says otherwise. ``batching``: how a family solve runs
    over its members (:func:`_batching`: "vmap", "map" or "auto")."""
    from optimize import qft_tuner as qt

    t0 = time.perf_counter()
    members = list(members)
    for m in members:
        if m.structure.kind != "controller":
            raise QFTInputError("structure.kind", m.structure.kind, "tune a controller structure")
    Ss, sts = [], []
    for m in members:
        o = m.options
        samples = (m.initial_samples if m.initial_samples is not None
                   else qt.template_samples(m.plant, o.n_sobol, o.seed))
        S = qt.setup_tuning(m.plant, m.specs, m.design_omegas, m.structure, o, m.reference)
        Ss.append(S)
        sts.append(qt.TuneState(samples, S.seeds))
    total = sum(S.options.max_rounds * (S.options.solver.n_outer * S.options.solver.n_inner
                                        + S.options.solver.lbfgs_steps) for S in Ss)
    bar = tqdm(total=total, desc=f"tuning a family of {len(members)}", unit="it", disable=not progress, leave=False)
    results: list = [None] * len(members)
    running = list(range(len(members)))
    r = 0
    while running:
        tr0 = time.perf_counter()
        problems = {i: qt.round_problem(Ss[i], sts[i]) for i in running}
        groups: dict = {}
        for i in running:
            groups.setdefault(_signature(Ss[i], problems[i][0]), []).append(i)
        if r == 0:
            for g in groups.values():
                for i in g:
                    members[i].mode = (modes[i] if modes is not None else
                                       "vectorised" if len(g) >= min_group else "sequential")
        recs, times = {}, {}
        for g in groups.values():
            seq = [i for i in g if members[i].mode == "sequential"]
            vec = [i for i in g if members[i].mode != "sequential"]
            for i in seq:           # exactly tune()'s search
                _, _, rec, tm = qt.search_round(Ss[i], sts[i], r, bar, built=problems[i])
                recs[i], times[i] = rec, (tr0, tm[1], tm[2])
            if vec:
                tb, ts = _family_search(Ss, sts, problems, vec, r, bar, recs, batching)
                for i in vec:
                    times[i] = (tr0, tb, ts)
        nxt = []
        for i in running:
            problem, n_cap = problems[i]
            shift = time.perf_counter() - times[i][2]     # this member's stages time from now on
            stop = qt.finish_round(Ss[i], sts[i], r, problem, n_cap, recs[i],
                                   tuple(t + shift for t in times[i]), verify_result)
            if stop or r + 1 >= Ss[i].options.max_rounds:
                sts[i].tightened = qt.tighten(Ss[i], sts[i], verify_result)
                results[i] = qt.tune_result(Ss[i], sts[i], t0)
                results[i].family_mode = members[i].mode
                if on_done is not None:
                    on_done(i, results[i])
            else:
                nxt.append(i)
        running = nxt
        r += 1
    bar.close()
    return results


def _padded(n: int, r: int, batching: str) -> int:
    """Family axis of a solve of ``n`` members in round ``r``: the next power of two, so a
    handful of compiled sizes serve every round (and vmapped batches of some sizes, e.g. 3, round
    the gradients differently from the one-member solver)."""
    return pow2(n)


def _family_search(Ss, sts, problems, idx, r: int, bar, recs, batching=None):
    """One family solve of round r for members ``idx`` (same signature); fills ``recs``."""
    from optimize import qft_tuner as qt

    S0 = Ss[idx[0]]
    solve, evaluate = family_solver(S0.structure, S0.pf, S0.options.solver, batching)
    V = _padded(len(idx), r, _batching(batching))
    pad = idx + [idx[0]] * (V - len(idx))
    data = _stack([problems[i][0].data for i in pad])
    req = np.stack([np.asarray(problems[i][0].required, float) for i in pad])
    lo = np.stack([np.asarray(Ss[i].bounds[0], float) for i in pad])
    hi = np.stack([np.asarray(Ss[i].bounds[1], float) for i in pad])
    need_init = [i for i in idx if sts[i].init_theta is None]
    screened: dict = {}
    if need_init:
        f0, c0 = evaluate(np.stack([Ss[i].seeds for i in pad]), data, req)
        for v, i in enumerate(idx):
            if sts[i].init_theta is None:
                qt.set_initial(Ss[i], sts[i], f0[v], c0[v])
                if Ss[i].options.n_screen and Ss[i].options.n_starts >= 2:   # as the one-by-one tuner
                    sts[i].theta0, screened[i] = qt.screened_starts(Ss[i], problems[i][0])

    def cb(n, f, c):
        bar.update(n * len(idx))
        bar.set_postfix(round=r + 1, members=len(idx))
    tb = time.perf_counter()
    th0 = np.stack([sts[i].theta0 for i in pad])
    # the one-by-one tuner's flags (optimize.qft_tuner.search_round): feasible starts skip phase 1 and,
    # with the SLSQP polish to follow, get a short solve
    _, c0 = evaluate(th0, data, req)
    n_ok = np.sum(np.asarray(c0) >= 0, -1)
    flags = np.array([qt.solve_flags(Ss[i].options, int(n_ok[v])) for v, i in enumerate(pad)])
    theta, f, c, stats = solve(th0, data, lo, hi, req, cb, feasibility=flags[:, 0], short=flags[:, 1])
    for v, i in enumerate(idx):
        th, fv, cv, polished = theta[v], f[v], c[v], None
        if Ss[i].options.n_polish:     # SLSQP polish of the member's best points, as the one-by-one tuner
            th, fv, cv, polished = qt.polish_best(Ss[i], problems[i][0], th, fv, cv)
        recs[i] = qt.search_record(Ss[i], sts[i], r, th, fv, cv, stats[v])
        recs[i]["n_feasible_at_start"] = int(n_ok[v])
        if i in screened:
            recs[i]["screening"] = screened[i]
        if polished is not None:
            recs[i]["polish"] = polished
    ts = time.perf_counter()
    return tb, ts
