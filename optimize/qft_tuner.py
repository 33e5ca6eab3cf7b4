"""Automatic QFT loop shaping: minimise the controller's high-frequency gain against the bounds.

``tune(plant, specs, design_omegas, structure, options)`` runs rounds of

1. templates and bounds of the round's plant set (nominal, box vertices, Sobol points, plus the
   worst plants found so far), for the continuous and, if asked, the sampled 400 Hz loop;
2. min 20·log10(k_hf) s.t. bound margins at every design frequency, dense-grid spec margins for
   every template plant and nominal closed-loop stability (:mod:`optimize.solver`), from
   ``n_starts`` starts in one vmapped batch: in round 1 the best of ``n_screen`` Sobol controller
   shapes, each at its least bound-meeting gain (:mod:`optimize.screening`), plus classical seeds
   and the reference; then the ``n_polish`` best points are polished by SLSQP on the exact
   margins (:mod:`optimize.polish`);
3. the prefilter fit (:mod:`optimize.prefilter`);
4. the worst-case plant search over the box (:mod:`optimize.worst_plant_search`) and the classical
   verifier ``qftjax.verify.verify``; violating plants are added to the template and the
   round repeats;
5. once a round verifies, :func:`tighten`: the winner (with its prefilter), polished to ``tighten_margin_db`` (below
   the solve's ``margin_db``), replaces it if it verifies with a lower k_hf.

A design is accepted only when the verifier passes it (``TuneResult.passed``); otherwise the
result says the problem looks infeasible for the structure and names the blocking bounds.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from optimize.constraints import build_problem, constraint_fn, describe_violation
from optimize.loop import controller_tf
from optimize.prefilter import prefilter_bands, prefilter_tf, refine_prefilter, step_data
from optimize.seeding import classical_seeds
from optimize.solver import SolverOptions, make_solver
from optimize.structures import DEFAULT_PREFILTER, Structure, jitted, search_box
from optimize.worst_plant_search import make_margin_fn, worst_case_search
from qftjax.config import VerificationConfig
from qftjax.config.budget import DEFAULT_STARTS
from qftjax.errors import QFTInputError
from qftjax.linear.tf import TransferFunction
from qftjax.loop import SampledLoop
from qftjax.uncertainty import bucket_size, concat_samples, n_samples, pad_samples
from qftjax.verify import verify

# the last stage re-polishes the verified winner to this margin (dB): the solve aims at
# SolverOptions.margin_db (0.05) for the verifier's denser grid, which costs ~1.5 % of k_hf where
# the verifier would accept less (issue 27); 0.015 = the acceptance margin (0.01) + a third
TIGHTEN_MARGIN_DB = 0.015
TIGHTEN_TRIES = 3           # tighten attempts (each adds the plants the last one failed on)

# the controller's roots are capped at this multiple of the highest design frequency (issue 27): a zero a
# decade above the band still shapes the loop's phase there; one six decades above only lowers k_hf
MAX_ROOT_MULTIPLE = 10.0

_OPTION_KEYS = {"n_starts", "seed", "margin_db", "max_rounds", "n_sobol", "n_dense", "discrete", "rate_hz",
                "derivative_filter_hz", "delay_samples", "n_outer", "n_inner", "lbfgs_steps", "learning_rate",
                "n_verify_random", "worst_case_random", "prefilter", "prefilter_plants", "tracking_margin_db",
                "min_root_rad_s", "max_root_multiple", "search_box_decades", "n_screen", "screen_pad",
                "n_polish", "tighten_margin_db", "n_screen_global"}


@dataclass(frozen=True)
class TuneOptions:
    n_starts: int = DEFAULT_STARTS          # one definition: the memory budget sizes this default
    seed: int = 0
    max_rounds: int = 4
    n_sobol: int = 8                        # template: nominal + vertices + n_sobol Sobol points
    n_dense: int = 120                      # dense grid points used while tuning
    discrete: SampledLoop | None = None     # the flown sampled loop (both loops are constrained, and verified)
    solver: SolverOptions = SolverOptions()
    n_verify_random: int = 1000
    worst_case_random: int = 256
    prefilter: Structure | None = DEFAULT_PREFILTER
    tracking_margin_db: float = 0.5         # TU/TL tightened by this in the joint solve
    prefilter_plants: int = 64             # fresh plants for the prefilter band and step fit
    min_root_rad_s: float | None = None    # lower bound on every tuned root/natural frequency (None: none)
    search_box_decades: float = 6.0        # search box half-width around the problem's scale (decades;
                                           # optimize.structures.search_box)
    max_root_multiple: float | None = MAX_ROOT_MULTIPLE  # controller roots <= this x the highest design
                                           # frequency: k_hf is then measured where the loop is shaped
                                           # (None: only the search box limits them)
    verification: VerificationConfig | None = None  # the config's [verification]: the tuner's own verify call
                                                    # uses its seed, grid and step horizon (None: defaults)
    n_screen: int = 8192                   # Sobol candidates screened against round 1's constraints
                                           # (0: off; optimize.screening), the best become starts
    screen_pad: float = 1.0                # screening box: the classical seeds' span ± this (log units)
    n_screen_global: int = 2048            # ... and this many more over the whole search box (0: off)
    n_polish: int = 4                      # best points of each solve polished by SLSQP (0: off;
                                           # optimize.polish)
    tighten_margin_db: float | None = TIGHTEN_MARGIN_DB  # the verified winner is re-polished to this
                                           # margin (dB) and kept if it verifies (None: off; :func:`tighten`)

    def __post_init__(self):
        if not (isinstance(self.n_starts, int) and self.n_starts >= 1):
            raise QFTInputError("design.tune.n_starts", self.n_starts, "an integer >= 1 (16 or more recommended)")
        if not (isinstance(self.max_rounds, int) and 1 <= self.max_rounds <= 20):
            raise QFTInputError("design.tune.max_rounds", self.max_rounds, "an integer 1..20")

    @classmethod
    def from_dict(cls, d: dict, field: str = "design.tune") -> "TuneOptions":
        """Options part of the ``[design.tune]`` table (structure keys are ignored here)."""
        from optimize.structures import STRUCTURE_KEYS
        unknown = set(d) - _OPTION_KEYS - set(STRUCTURE_KEYS)
        if unknown:
            k = sorted(unknown)[0]
            raise QFTInputError(f"{field}.{k}", d[k], f"allowed keys: {sorted(_OPTION_KEYS | set(STRUCTURE_KEYS))}")
        kw: dict[str, Any] = {}     # keyword arguments of TuneOptions
        sk: dict[str, Any] = {}     # ... and of SolverOptions
        for k in ("n_starts", "seed", "max_rounds", "n_sobol", "n_dense", "n_verify_random", "worst_case_random",
                  "prefilter_plants", "n_screen", "n_screen_global", "n_polish"):
            if k in d:
                if isinstance(d[k], bool) or not isinstance(d[k], int) or d[k] < 0:
                    raise QFTInputError(f"{field}.{k}", d[k], "a non-negative integer")
                kw[k] = d[k]
        if "min_root_rad_s" in d:
            v = d["min_root_rad_s"]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v > 0):
                raise QFTInputError(f"{field}.min_root_rad_s", v, "a frequency > 0 rad/s")
            kw["min_root_rad_s"] = float(v)
        if "max_root_multiple" in d:
            v = d["max_root_multiple"]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and 1.0 <= v <= 1e6):
                raise QFTInputError(f"{field}.max_root_multiple", v,
                                    "a number in [1, 1e6] (times the highest design frequency)")
            kw["max_root_multiple"] = float(v)
        if "search_box_decades" in d:
            v = d["search_box_decades"]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.5 <= v <= 30):
                raise QFTInputError(f"{field}.search_box_decades", v, "a number of decades in [0.5, 30]")
            kw["search_box_decades"] = float(v)
        if "screen_pad" in d:
            v = d["screen_pad"]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v <= 10):
                raise QFTInputError(f"{field}.screen_pad", v, "a width in (0, 10] (natural-log units)")
            kw["screen_pad"] = float(v)
        if "tighten_margin_db" in d:
            v = d["tighten_margin_db"]
            if v is False:
                kw["tighten_margin_db"] = None
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 <= v <= 6):
                raise QFTInputError(f"{field}.tighten_margin_db", v, "a margin in [0, 6] dB, or false (off)")
            else:
                kw["tighten_margin_db"] = float(v)
        if "tracking_margin_db" in d:
            v = d["tracking_margin_db"]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 <= v < 6):
                raise QFTInputError(f"{field}.tracking_margin_db", v, "a number in [0, 6) dB")
            kw["tracking_margin_db"] = float(v)
        for k, typ in (("n_outer", int), ("n_inner", int), ("lbfgs_steps", int), ("learning_rate", float),
                       ("margin_db", float)):
            if k in d:
                v = d[k]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                    raise QFTInputError(f"{field}.{k}", v, "a finite number >= 0")
                sk[k] = typ(v)
        if sk:
            kw["solver"] = SolverOptions(**sk)
        disc = d.get("discrete", False)
        if not isinstance(disc, bool):
            raise QFTInputError(f"{field}.discrete", disc, "true or false")
        if disc:
            kw["discrete"] = SampledLoop(float(d.get("rate_hz", 400.0)), float(d.get("derivative_filter_hz", 20.0)),
                                         computation_delay_samples=int(d.get("delay_samples", 1)))
        if "prefilter" in d:
            kw["prefilter"] = Structure.from_dict(d["prefilter"], f"{field}.prefilter", kind="prefilter")
        return cls(**kw)


@dataclass
class TuneResult:
    controller: TransferFunction
    prefilter: TransferFunction | None
    hf_gain: float
    structure: Structure
    theta: np.ndarray
    prefilter_structure: Structure | None
    prefilter_theta: np.ndarray | None
    passed: bool
    status: str                               # "verified" | "infeasible" (proven) | "no_feasible_design_found"
                                              # | "not_verified"
    best_per_start: list                      # 20·log10 k_hf per start of the last round (None: infeasible)
    rounds: list
    wall_time_s: float
    verification: dict | None
    initial_controller: TransferFunction
    diagnosis: list = field(default_factory=list)
    if TYPE_CHECKING:
        # set after construction by tune_result (and tune); not fields: to_json reads them with getattr
        proof: list = field(init=False)
        advice: str | None = field(init=False)
        search_time_s: float = field(init=False)
        verify_time_s: float = field(init=False)
        resumed_from: dict | None = field(init=False)
        samples: dict = field(init=False)      # the last round's plant set (template + worst-case plants)
        tightened: dict | None = field(init=False)  # the last stage's record (qft_tuner.tighten)

    def to_json(self) -> dict:
        return {"status": self.status, "passed": self.passed, "hf_gain": self.hf_gain,
                "structure": self.structure.to_dict(), "controller": self.structure.describe(self.theta),
                "prefilter_structure": None if self.prefilter_structure is None else self.prefilter_structure.to_dict(),
                "prefilter": None if self.prefilter is None else {"num": np.asarray(self.prefilter.num).tolist(),
                                                                  "den": np.asarray(self.prefilter.den).tolist()},
                "initial_controller": {"num": np.asarray(self.initial_controller.num).tolist(),
                                       "den": np.asarray(self.initial_controller.den).tolist()},
                "best_objective_per_start_db": self.best_per_start, "n_starts": len(self.best_per_start),
                "rounds": self.rounds, "wall_time_s": self.wall_time_s,
                "search_time_s": getattr(self, "search_time_s", None),
                "verify_time_s": getattr(self, "verify_time_s", None), "verification": self.verification,
                "diagnosis": self.diagnosis, "infeasibility_proof": getattr(self, "proof", []),
                "advice": getattr(self, "advice", None), "resumed_from": getattr(self, "resumed_from", None),
                "tighten": getattr(self, "tightened", None),
                "note": "accepted only if the classical verifier passes (verification.passed); never the tuner's loss"}


_SOLVERS: dict = {}


def template_samples(plant, n_sobol: int, seed: int) -> dict:
    box = plant.box
    parts = [box.sample(1, "vertices", include_nominal=True)]
    if n_sobol:
        parts.append(box.sample(n_sobol, "sobol", seed=seed))
    return concat_samples(*parts)


def reference_theta(structure: Structure, pf: Structure | None, controller, prefilter, specs, seed: int = 0):
    """theta of a given (hand) design in the tuner's parameterisation, or None when the
    controller does not fit the structure; a prefilter that does not fit the prefilter structure
    is replaced by a classical prefilter seed."""
    if controller is None:
        return None
    try:
        th = structure.from_coefficients(np.asarray(controller.num, float), np.asarray(controller.den, float), tol=1e-6)
    except QFTInputError:
        return None
    if pf is None:
        return th
    thF = None
    if prefilter is not None:
        try:
            thF = pf.from_coefficients(np.asarray(prefilter.num, float), np.asarray(prefilter.den, float), tol=1e-6)
        except QFTInputError:
            thF = None
    if thF is None:
        thF = prefilter_seeds(pf, specs, 1, seed)[0]
    return np.concatenate([th, thF])


# ----------------------------------------------------------------------------- the round steps
# :func:`tune` runs them for one problem; :func:`optimize.family.tune_family` runs the same steps
# for many problems, with one vectorised solve per round in place of :func:`search_round`.
@dataclass(frozen=True)
class TuneSetup:
    """What a tuning run fixes before its first round."""

    plant: Any
    specs: Any                   # sequence of qftjax.specs.Spec
    design_omegas: Any
    structure: Structure
    options: TuneOptions
    pf: Structure | None            # prefilter structure (None: no tracking spec)
    cfn: Any                     # constraints(theta, data) -> margins
    solve: Any                   # see optimize.solver.make_solver
    evaluate: Any
    seeds: np.ndarray               # (n_starts, n) classical starts (the last one: the reference)
    ref_theta: np.ndarray | None    # the reference design's theta, when it fits the structure
    bounds: tuple                   # (lo, hi) per theta entry
    loops: list                     # [None] or [None, the sampled loop]

    @property
    def nC(self) -> int:
        return self.structure.n_params

    @property
    def disc(self) -> SampledLoop | None:
        return self.options.discrete


@dataclass
class TuneState:
    """What one round hands to the next (and the last one to the result)."""

    samples: dict                   # template plants
    theta0: np.ndarray              # starts of the next solve
    rounds: list = field(default_factory=list)
    theta: np.ndarray | None = None     # last solve: every start's point, objective, min margin
    f: np.ndarray | None = None
    c: np.ndarray | None = None
    best: np.ndarray | None = None      # best point (controller + prefilter theta)
    F_theta: np.ndarray | None = None
    ver: dict | None = None             # last verifier report
    t_verify: float = 0.0
    init_theta: np.ndarray | None = None
    margin_fn: Any = None            # optimize.worst_plant_search.MarginFn of the worst-case search, built once
    tightened: dict | None = None    # the record of the last stage (:func:`tighten`)


def setup_tuning(plant, specs, design_omegas, structure: Structure, options: TuneOptions,
                 reference: tuple[TransferFunction | None, TransferFunction | None] | None) -> TuneSetup:
    """Objective, constraints, the (cached) compiled solver, starts and box of a tuning run."""
    has_tracking = any(s.kind == "tracking" for s in specs)
    pf = options.prefilter if has_tracking else None
    nC = structure.n_params
    objective = lambda th: 20.0 * jnp.log10(structure.hf_gain(th[:nC]))  # noqa: E731
    cfn = constraint_fn(structure, pf)
    key = (structure, pf, options.solver)
    if key not in _SOLVERS:  # one compiled solver per structure: sweeps and rounds reuse it
        _SOLVERS[key] = make_solver(objective, cfn, options.solver)
    solve, evaluate = _SOLVERS[key]
    seeds = classical_seeds(structure, plant.nominal(), design_omegas, options.n_starts, options.seed)
    if pf is not None:
        seeds = np.concatenate([seeds, prefilter_seeds(pf, specs, options.n_starts, options.seed)], -1)
    ref_theta = None if reference is None else reference_theta(structure, pf, *reference, specs, options.seed)
    bounds = tuner_box(structure, pf, plant.nominal(), design_omegas, options)
    seeds = np.clip(seeds, bounds[0], bounds[1])
    if ref_theta is not None and np.all(np.isfinite(ref_theta)):  # the reference replaces the last (jittered) start
        seeds[-1] = np.clip(ref_theta, bounds[0], bounds[1])
    disc = options.discrete
    loops = [None] if disc is None else [None, disc]
    return TuneSetup(plant, specs, design_omegas, structure, options, pf, cfn, solve, evaluate,
                     seeds, ref_theta, bounds, loops)


def tuner_box(structure: Structure, pf: Structure | None, plant_nominal, design_omegas,
              options: TuneOptions) -> tuple[np.ndarray, np.ndarray]:
    """The box (lo, hi) on θ = [controller, prefilter] the tuner searches: the problem-scaled
    search box (``search_box_decades``), the controller's roots capped at ``max_root_multiple`` ×
    the highest design frequency, every root above ``min_root_rad_s``."""
    lo, hi = structure.bounds(options.min_root_rad_s, **search_box(structure, plant_nominal, design_omegas,
                                                                   options.search_box_decades,
                                                                   options.max_root_multiple))
    if pf is not None:
        bF = pf.bounds(options.min_root_rad_s, **search_box(pf, plant_nominal, design_omegas,
                                                            options.search_box_decades))
        lo, hi = np.concatenate([lo, bF[0]]), np.concatenate([hi, bF[1]])
    return lo, hi


def search_round(S: TuneSetup, st: TuneState, r: int, bar, built=None):
    """Round r's template problem and batched solve; sets ``st.theta/f/c/best``. Returns
    (problem, padded template size, round record, (t_start, t_solve_start, t_solve_end)).
    ``built``: the round's (problem, padded size) when already built (:func:`round_problem`)."""
    tr0 = time.perf_counter()
    problem, n_cap = round_problem(S, st) if built is None else built

    def cb(n, f, c):
        bar.update(n)
        ok = c >= 0
        bar.set_postfix(round=r + 1, feasible=int(ok.sum()),
                        best_khf=f"{10 ** (np.min(f[ok]) / 20):.4g}" if ok.any() else "-")
    screened = None
    if st.init_theta is None:
        set_initial(S, st, *S.evaluate(S.seeds, problem.data, problem.required))
        if S.options.n_screen and S.options.n_starts >= 2:
            st.theta0, screened = screened_starts(S, problem)
    tb = time.perf_counter()
    # feasible starts (jointly, prefilter included) skip the solver's feasibility-first phase and
    # get a short augmented-Lagrangian phase when the SLSQP polish follows (solve_flags)
    n_ok = int(np.sum(S.evaluate(st.theta0, problem.data, problem.required)[1] >= 0))
    feasibility, short = solve_flags(S.options, n_ok)
    theta, f, c, stats = S.solve(st.theta0, problem.data, cb, bounds=S.bounds, required=problem.required,
                                 feasibility=feasibility, short=short)
    polished = None
    if S.options.n_polish:
        theta, f, c, polished = polish_best(S, problem, theta, f, c)
    ts = time.perf_counter()
    rec = search_record(S, st, r, theta, f, c, stats)
    rec["n_feasible_at_start"] = n_ok
    if screened is not None:
        rec["screening"] = screened
    if polished is not None:
        rec["polish"] = polished
    return problem, n_cap, rec, (tr0, tb, ts)


def solve_flags(options: TuneOptions, n_feasible_starts: int) -> tuple[bool, bool]:
    """(run the solver's feasibility-first phase, keep its solve short) for starts of which
    ``n_feasible_starts`` are feasible. With the SLSQP polish to follow (it finishes from the best
    points): neither phase 1 nor a long solve once any start is feasible. Without it: phase 1
    unless at least half are, and the full solve."""
    if options.n_polish:
        return n_feasible_starts < 1, n_feasible_starts >= 1
    return n_feasible_starts < max(1, options.n_starts // 2), False


def polish_best(S: TuneSetup, problem, theta, f, c):
    """SLSQP polish (optimize.polish) of the ``n_polish`` best points of a solve (feasible by
    objective, then the least violating); returns the updated (theta, f, c) and a record."""
    from optimize.polish import polish
    t0 = time.perf_counter()
    nC = S.nC
    order = np.lexsort((np.where(c >= 0, f, np.inf), -np.where(c >= 0, 0.0, c)))[: S.options.n_polish]
    objective = lambda th: 20.0 * jnp.log10(S.structure.hf_gain(th[:nC]))  # noqa: E731
    th, fp, cp, recs = polish(objective, S.cfn, (S.structure, S.pf), theta[order], problem.data,
                              problem.required, S.bounds, margin_db=S.options.solver.margin_db)
    theta, f, c = np.array(theta), np.array(f), np.array(c)
    theta[order], f[order], c[order] = th, fp, cp
    return theta, f, c, {"n": int(order.size), "time_s": time.perf_counter() - t0, "points": recs}


SPAN_SEEDS = 64     # classical seeds whose span (± screen_pad) is the screening box, whatever n_starts


def _seed_span(S: TuneSetup) -> np.ndarray:
    """``SPAN_SEEDS`` classical seeds (controller, then prefilter entries): the prior box of the screen."""
    seeds = classical_seeds(S.structure, S.plant.nominal(), S.design_omegas, SPAN_SEEDS, S.options.seed)
    if S.pf is not None:
        seeds = np.concatenate([seeds, prefilter_seeds(S.pf, S.specs, SPAN_SEEDS, S.options.seed)], -1)
    return seeds


def screened_starts(S: TuneSetup, problem):
    """Round 1's starts: the best points of a Sobol screen of the controller (optimize.screening),
    each with its best prefilter start, then the leading classical seeds and the reference
    (a quarter of the starts, at least one each). Returns (starts, screening record)."""
    from optimize import screening as scr
    o, nC = S.options, S.nC
    t0 = time.perf_counter()
    n_classical = max(2, o.n_starts // 4)
    keep = max(o.n_starts - n_classical, 1)
    objective = lambda th: 20.0 * jnp.log10(S.structure.hf_gain(th))  # noqa: E731
    span = _seed_span(S)
    box = scr.screening_box(span[:, :nC], (S.bounds[0][:nC], S.bounds[1][:nC]), o.screen_pad)
    cfn_c = constraint_fn(S.structure, None)
    res = scr.screen(S.structure, objective, cfn_c, (S.structure, "controller"),
                     problem.data, problem.required, box, o.n_screen, o.seed + 101, keep, o.solver.margin_db)
    th = res.pop("theta")
    f, c = res.pop("f"), res.pop("c")
    if o.n_screen_global:
        # the seeds' span holds the classical basins; the whole box may hold a better one (a zero
        # far below the band, say): a coarser screen of it competes for the kept places
        full = (np.asarray(S.bounds[0][:nC], float), np.asarray(S.bounds[1][:nC], float))
        g = scr.screen(S.structure, objective, cfn_c, (S.structure, "controller"), problem.data,
                       problem.required, full, o.n_screen_global, o.seed + 107, keep, o.solver.margin_db)
        th, f, c = (np.concatenate([a, g[k]]) for a, k in ((th, "theta"), (f, "f"), (c, "c")))
        idx = scr.select(th, f, c, keep, 0.15)
        res["global"] = {"n_screened": g["n_screened"], "n_feasible": g["n_feasible"],
                         "best_feasible_db": g["best_feasible_db"],
                         "n_kept": int(np.sum(idx >= th.shape[0] - g["theta"].shape[0]))}
        th, f, c = th[idx], f[idx], c[idx]
    if S.pf is not None:
        box_f = scr.screening_box(span[:, nC:], (S.bounds[0][nC:], S.bounds[1][nC:]), o.screen_pad)
        th = scr.pair_prefilters(S.structure, S.pf, th, S.seeds[:, nC:], problem.data, box_f, 2048, o.seed + 103)
    starts = np.concatenate([th, S.seeds[:n_classical - 1], S.seeds[-1:]])[: o.n_starts]
    if starts.shape[0] < o.n_starts:
        starts = np.concatenate([starts, S.seeds[n_classical - 1:-1]])[: o.n_starts]
    starts = np.clip(starts, S.bounds[0], S.bounds[1])
    res.update({"n_kept": int(th.shape[0]), "n_kept_feasible": int(np.sum(c >= 0)),
                "box": [[float(a), float(b)] for a, b in zip(*box)],
                "best_kept_hf_gain": float(10 ** (f[0] / 20)) if np.isfinite(f[0]) else None,
                "time_s": time.perf_counter() - t0})
    return starts, res


def round_problem(S: TuneSetup, st: TuneState):
    """The round's template problem (templates, bounds, dense responses) and padded template size."""
    o = S.options
    # template plants padded to a bucket (16, 32, 64, ...): one compiled solver serves every
    # round (and every problem of a sweep) with the same bucket; a round that adds plants past
    # the bucket compiles once more
    n_cap = bucket_size(n_samples(st.samples))
    problem = build_problem(S.structure, S.plant, S.specs, pad_samples(st.samples, n_cap), S.design_omegas, S.disc,
                            o.n_dense, prefilter=S.pf, tracking_margin_db=o.tracking_margin_db)
    return problem, n_cap


def set_initial(S: TuneSetup, st: TuneState, f0, c0):
    """The initial controller (reported beside the result): the best feasible seed, else the least violating."""
    st.init_theta = (S.seeds[int(np.argmax(c0))] if not np.any(c0 >= 0)
                     else S.seeds[int(np.argmin(np.where(c0 >= 0, f0, np.inf)))])


# the winner among a solve's points: every feasible point within this relative k_hf of the least
# is a tie (rounding and XLA flags move a converged optimum by ~1e-12); ties go to the smallest θ
SELECT_REL_TOL = 1e-7
SELECT_DECIMALS = 6     # θ rounded to this many decimals (log units) to merge duplicates and order ties


def select_best(theta, f, c, rel_tol: float = SELECT_REL_TOL) -> int:
    """Index of a solve's winner, independent of the order of its points and of rounding: the
    feasible point (c >= 0) of least objective f (dB), every point within ``rel_tol`` (relative
    k_hf) of it counted as tied, ties broken by the smallest θ rounded to ``SELECT_DECIMALS``
    (lexicographic; duplicates merge); with no feasible point, the least violating."""
    theta, f, c = np.asarray(theta, float), np.asarray(f, float), np.asarray(c, float)
    feas = c >= 0
    if not feas.any():
        return int(np.argmax(c))
    fmin = float(np.min(f[feas]))
    tied = np.flatnonzero(feas & (f <= fmin + 20.0 * np.log10(1.0 + rel_tol)))
    key = np.round(theta[tied], SELECT_DECIMALS)
    return int(tied[np.lexsort(key.T[::-1])[0]])


def search_record(S: TuneSetup, st: TuneState, r: int, theta, f, c, stats) -> dict:
    """Takes one solve's result (every start's point, objective, min margin): sets
    ``st.theta/f/c/best``, returns the round record."""
    st.theta, st.f, st.c = theta, f, c
    feas = c >= 0
    i = select_best(theta, f, c)
    st.best = theta[i]
    return {"round": r + 1, "n_template_plants": n_samples(st.samples), "n_feasible_starts": int(feas.sum()),
            "best_hf_gain": float(10 ** (f[i] / 20)), "best_min_margin_db": float(c[i]),
            "solver": stats.to_dict(),
            "reference_start": None if S.ref_theta is None else {"feasible": bool(feas[-1]),
                                                                 "hf_gain": float(10 ** (f[-1] / 20))}}


def _fit_prefilter(S: TuneSetup, st: TuneState, r: int, n_cap: int, C, rec: dict):
    """Prefilter: band + step envelope on a fresh plant draw; sets ``st.F_theta`` and ``st.best``."""
    o, nC = S.options, S.nC
    assert st.best is not None and S.pf is not None  # after the round's search; only with a prefilter
    thC = st.best[:nC]
    vs = concat_samples(st.samples, S.plant.box.sample(o.prefilter_plants + n_cap - n_samples(st.samples),
                                                       "uniform", seed=o.seed + 5 + r))
    bands = prefilter_bands(S.plant, S.structure, thC, S.specs, vs, S.design_omegas, S.disc)
    vc = o.verification or VerificationConfig(seed=o.seed)
    # the step envelope is fitted exactly when the verifier will check it
    steps = step_data(S.plant, C, S.specs, vs, S.disc) if vc.step_envelope else []
    st.F_theta, bm, sm = refine_prefilter(S.pf, st.best[nC:], bands, steps)
    st.best = np.concatenate([thC, st.F_theta])
    rec.update({"prefilter_band_margin_db": bm, "prefilter_step_margin": sm})


def _worst_case(S: TuneSetup, st: TuneState, r: int, thC):
    """Worst-case plant search over the box for the round's design: (violating plants, worst
    margin dB)."""
    o = S.options
    if st.margin_fn is None:
        st.margin_fn = make_margin_fn(S.plant, S.structure, S.specs, S.design_omegas, S.disc, o.n_dense)
    g = st.margin_fn
    F_loops = tuple(None if S.pf is None else jitted(S.pf, "freqresp")(
                        jnp.asarray(np.asarray(st.F_theta, np.float64)),
                        jnp.asarray(w if d is None else d.warp(np.asarray(w), np)))
                    for w, d in zip(g.grids, S.loops))
    bad, _, worst = worst_case_search(S.plant, g, jnp.asarray(thC), F_loops, o.worst_case_random,
                                      seed=o.seed + r)
    return bad, worst


def _verify_design(S: TuneSetup, st: TuneState, C, bad: dict, rec: dict) -> dict:
    """Classical verification of the round's design (sets ``st.ver``); returns the violating
    plants with the verifier's worst plants added."""
    o = S.options
    tv = time.perf_counter()
    F = None if S.pf is None else prefilter_tf(S.pf, st.F_theta)
    vc = o.verification or VerificationConfig(seed=o.seed)
    st.ver = verify(S.plant, C, F, S.specs, template_samples=st.samples, design_omegas=S.design_omegas,
                    n_random=o.n_verify_random, seed=vc.seed, n_freq=vc.n_frequencies,
                    step_time_s=vc.step_time_s, loop=S.disc, step_envelope=vc.step_envelope,
                    nyquist_cross_check=vc.nyquist_cross_check).to_json()
    st.t_verify += time.perf_counter() - tv
    rec["verifier_passed"] = bool(st.ver["passed"])
    vb = _verifier_worst(st.ver)
    return concat_samples(bad, vb) if (n_samples(bad) and vb) else (bad if n_samples(bad) else vb)


def _augment(S: TuneSetup, st: TuneState, bad: dict):
    """Next round: the violating plants join the template; starts = the best half of this
    round's points plus the leading classical seeds."""
    n = S.options.n_starts
    assert st.theta is not None and st.f is not None and st.c is not None  # set by search_record
    st.samples = concat_samples(st.samples, _dedupe(bad, 8))
    order = np.argsort(np.where(st.c >= 0, st.f, np.inf))
    st.theta0 = np.concatenate([st.theta[order[: n // 2]], S.seeds[: n - n // 2]])


def finish_round(S: TuneSetup, st: TuneState, r: int, problem, n_cap: int, rec: dict, times,
                 verify_result: bool) -> bool:
    """The stages of round r after its search (prefilter, worst case, verification,
    augmentation); True = stop."""
    o = S.options
    last = r == o.max_rounds - 1
    tr0, tb, ts = times
    assert st.c is not None and st.best is not None  # set by the round's search (search_record)
    if not np.any(st.c >= 0):
        rec["blocking"] = describe_violation(problem,
                                             np.asarray(S.cfn(jnp.asarray(st.best), problem.data)) - problem.required)
        rec["proof"] = problem.empty_bounds
        st.rounds.append(rec)
        return True
    thC = st.best[:S.nC]
    C = controller_tf(S.structure, thC)
    if S.pf is not None:
        _fit_prefilter(S, st, r, n_cap, C, rec)
    tp = time.perf_counter()
    bad, worst = _worst_case(S, st, r, thC)
    rec["worst_case_margin_db"] = worst
    rec["timing_s"] = {"build": tb - tr0, "solve": ts - tb, "prefilter": tp - ts,
                       "worst_case": time.perf_counter() - tp}
    st.ver = None
    if verify_result and (worst >= -1e-4 or last):
        bad = _verify_design(S, st, C, bad, rec)
    n_bad = n_samples(bad) if bad and len(next(iter(bad.values()))) else 0
    passed = st.ver is not None and st.ver["passed"]
    rec["added_plants"] = 0 if passed else min(n_bad, 8)
    rec["time_s"] = time.perf_counter() - tr0
    st.rounds.append(rec)
    if passed or n_bad == 0 or last:
        return True
    _augment(S, st, bad)
    return False


def tighten(S: TuneSetup, st: TuneState, verify_result: bool = True) -> dict | None:
    """The last stage: the verified winner, polished again (SLSQP, :func:`optimize.polish.polish`)
    to ``tighten_margin_db`` instead of the solve's ``margin_db`` (its prefilter entries too, under
    the joint tracking constraints; not refitted: that cost 2 s a design), gets the worst-case
    search and the verifier; it replaces the winner only if it verifies with a lower
    k_hf. A failed attempt adds the plants it failed on to the plant set and tries again (at most
    ``TIGHTEN_TRIES``); the state is restored when none verifies. Returns the stage's record
    (None: off, or no verified winner)."""
    from optimize.polish import polish
    o = S.options
    m = o.tighten_margin_db
    if m is None or not verify_result or st.ver is None or not st.ver["passed"] or m >= o.solver.margin_db:
        return None
    assert st.best is not None
    t0 = time.perf_counter()
    nC = S.nC
    objective = lambda th: 20.0 * jnp.log10(S.structure.hf_gain(th[:nC]))  # noqa: E731
    k_hf = lambda th: float(np.asarray(jitted(S.structure, "hf_gain")(jnp.asarray(np.asarray(th[:nC], np.float64)))))  # noqa: E731
    saved = (st.samples, st.best, st.F_theta, st.ver)
    start = k_hf(st.best)
    rec: dict[str, Any] = {"margin_db": m, "start_hf_gain": start, "attempts": []}
    r = len(st.rounds)
    for _ in range(TIGHTEN_TRIES):
        problem, n_cap = round_problem(S, st)
        th, f, c, prec = polish(objective, S.cfn, (S.structure, S.pf), np.asarray(saved[1])[None], problem.data,
                                problem.required, S.bounds, margin_db=m)
        att: dict[str, Any] = {"n_template_plants": n_samples(st.samples), "margin_db": m, "polish": prec[0]}
        rec["attempts"].append(att)
        if not (c[0] >= 0 and k_hf(th[0]) < start * (1.0 - 1e-9)):
            break                   # no lower feasible point on this plant set
        st.best = th[0]
        C = controller_tf(S.structure, st.best[:nC])
        if S.pf is not None:
            # the polished prefilter (the joint solve's tracking constraints on the plant set);
            # the verifier judges it as it judges a refitted one
            st.F_theta = st.best[nC:]
        bad, worst = _worst_case(S, st, r, st.best[:nC])
        att.update({"hf_gain": k_hf(st.best), "worst_case_margin_db": worst})
        st.ver = None
        if worst >= -1e-4:
            bad = _verify_design(S, st, C, bad, att)
        if st.ver is not None and st.ver["passed"]:
            rec.update({"accepted": True, "hf_gain": att["hf_gain"], "time_s": time.perf_counter() - t0})
            return rec
        # the next attempt: the plants it failed on join the plant set, and the margin grows by
        # twice the verifier's worst deficit (a peak between the tuner's dense-grid frequencies)
        deficit = _verifier_deficit(st.ver)
        m = min(m + 2.0 * max(deficit, 1e-3), o.solver.margin_db) if deficit is not None else \
            0.5 * (m + o.solver.margin_db)
        if bad and len(next(iter(bad.values()))):
            st.samples = concat_samples(st.samples, _dedupe(bad, 8))
    st.samples, st.best, st.F_theta, st.ver = saved
    rec.update({"accepted": False, "hf_gain": start, "time_s": time.perf_counter() - t0})
    return rec


def _verifier_deficit(ver: dict | None) -> float | None:
    """How far (dB, > 0) the verifier's worst failing spec margin fell short; None when no
    failure has a margin in dB (stability, a step envelope) or there was no verification."""
    if ver is None:
        return None
    m = [d["margin_db"] for d in _verifier_failures(ver)
         if d.get("margin_db") is not None and d["spec"] != "step_envelope"]
    return float(-min(m)) if m else None


def tune_result(S: TuneSetup, st: TuneState, t0: float) -> TuneResult:
    """The TuneResult of the last round (status, diagnosis, timings)."""
    structure, pf, nC, best, F_theta, ver = S.structure, S.pf, S.nC, st.best, st.F_theta, st.ver
    assert best is not None and st.f is not None and st.c is not None  # set by search_record
    assert st.init_theta is not None  # set by set_initial in round 1's search
    rounds = st.rounds
    passed = bool(ver is not None and ver["passed"])
    none_found = bool(rounds) and rounds[-1]["n_feasible_starts"] == 0
    proof = rounds[-1].get("proof", []) if rounds else []
    # "infeasible" only with a proof: a composite bound empty at every phase of some design
    # frequency (no controller of any structure meets the specs on the template plants)
    status = "verified" if passed else ("infeasible" if none_found and proof else
                                        "no_feasible_design_found" if none_found else "not_verified")
    diag = rounds[-1].get("blocking", []) if rounds else []
    if ver is not None and not passed:
        diag = diag + _verifier_failures(ver)
    per_start = [float(v) if ok else None for v, ok in zip(st.f, st.c >= 0)]
    wall = time.perf_counter() - t0
    # F_theta is set (by _fit_prefilter) only with a prefilter structure
    res = TuneResult(controller_tf(structure, best[:nC]),
                     None if F_theta is None else prefilter_tf(cast(Structure, pf), F_theta),
                     float(np.asarray(jitted(structure, "hf_gain")(jnp.asarray(np.asarray(best[:nC], np.float64))))),
                     structure, np.asarray(best[:nC]),
                     pf if F_theta is not None else None, F_theta, passed, status, per_start, rounds,
                     wall, ver, controller_tf(structure, st.init_theta[:nC]), diag)
    res.proof = proof
    res.samples = st.samples
    res.tightened = st.tightened
    res.advice = _advice(status, diag, proof)
    res.search_time_s = wall - st.t_verify
    res.verify_time_s = st.t_verify
    return res


def tune(plant, specs, design_omegas, structure: Structure, options: TuneOptions = TuneOptions(),
         progress: bool = True, initial_samples: dict | None = None, verify_result: bool = True,
         reference=None, checkpoint=None, checkpoint_key: str = "") -> TuneResult:
    """Tune ``structure`` for ``plant`` against ``specs`` at ``design_omegas`` (rad/s).
    ``reference = (controller, prefilter)`` (a given design, e.g. the config's hand design or the
    vehicle's current tuning in a retuning script) becomes one extra start when it fits the
    structure. Stages: :func:`setup_tuning`, then per round :func:`search_round` (solve), :func:`_fit_prefilter`,
    :func:`_worst_case`, :func:`_verify_design`, :func:`_augment`; :func:`tune_result`.
    ``checkpoint`` (a file path): the state after every completed round is saved there, and a
    run finding a checkpoint with the same ``checkpoint_key`` continues after its last round, to
    the same result as an uninterrupted run (every round is deterministic given its state)."""
    t0 = time.perf_counter()
    if structure.kind != "controller":
        raise QFTInputError("structure.kind", structure.kind, "tune a controller structure")
    samples = initial_samples if initial_samples is not None else template_samples(plant, options.n_sobol, options.seed)
    S = setup_tuning(plant, specs, design_omegas, structure, options, reference)
    st = TuneState(samples, S.seeds)
    first, searched = 0, None
    if checkpoint is not None:
        saved = _load_round_checkpoint(checkpoint, checkpoint_key)
        if saved is not None:
            first, st, searched = saved
    resumed = None if checkpoint is None or (first == 0 and searched is None) else \
        {"round": first + 1, "after_search": searched is not None}
    total = options.max_rounds * (options.solver.n_outer * options.solver.n_inner + options.solver.lbfgs_steps)
    bar = tqdm(total=total, desc=f"tuning {options.n_starts} starts", unit="it", disable=not progress, leave=False)
    for r in range(first, options.max_rounds):
        if searched is not None and r == first:      # resumed after this round's search
            now = time.perf_counter()
            problem, n_cap = round_problem(S, st)
            rec, times = searched, (now, now, now)
        else:
            problem, n_cap, rec, times = search_round(S, st, r, bar)
            if checkpoint is not None:
                _save_round_checkpoint(checkpoint, checkpoint_key, r, st, searched=rec)
        if finish_round(S, st, r, problem, n_cap, rec, times, verify_result):
            break
        if checkpoint is not None:
            _save_round_checkpoint(checkpoint, checkpoint_key, r + 1, st)
    bar.close()
    st.tightened = tighten(S, st, verify_result)
    res = tune_result(S, st, t0)
    res.resumed_from = resumed
    return res


def _save_round_checkpoint(path, key: str, next_round: int, st: TuneState, searched: dict | None = None) -> None:
    """The state after a completed round, or (``searched``: that round's search record) after the
    search of round ``next_round``, the costly stage; the compiled margin function is rebuilt.
    Stored as a checked record (:mod:`qftjax.integrity`: checksum, version, the key's hash)."""
    import pickle

    from qftjax import integrity
    state = {k: v for k, v in vars(st).items() if k != "margin_fn"}
    payload = pickle.dumps({"key": key, "next_round": next_round, "state": state, "searched": searched})
    integrity.write_record(path, payload, kind="tuner", config_hash=integrity.config_digest(key))
    from qftjax.testhooks import pause_after_checkpoint
    pause_after_checkpoint("tuner")


def _load_round_checkpoint(path, key: str):
    """(round, state, that round's search record or None) of a checkpoint with the same key, else
    None; a checkpoint failing its check (corrupt, older version, other key) is reported in one
    line and moved aside, and the tuning starts over."""
    import pickle

    from qftjax import integrity
    payload = integrity.load_valid(path, kind="tuner", config_hash=integrity.config_digest(key),
                                   what="tuner checkpoint", action="tuning from the first round")
    if payload is None:
        return None
    try:
        d = pickle.loads(payload)
    except Exception as exc:   # intact bytes this code cannot load (e.g. a class that moved)
        integrity.discard(integrity.InvalidRecord(path, "unparsable", f"unloadable pickle ({exc!r})"),
                          "tuner checkpoint", "tuning from the first round")
        return None
    if d.get("key") != key:
        return None
    return d["next_round"], TuneState(**d["state"]), d.get("searched")


def _advice(status: str, diag: list, proof: list) -> str | None:
    """What the status means and what to try (None when verified)."""
    if status == "verified":
        return None
    if status == "infeasible":
        e = proof[0]
        return (f"proven infeasible: the composite bound is empty at every phase at {e['omega_rad_s']:g} rad/s "
                f"({e['loop']} loop; specs {e['blocking_specs'] or 'jointly'}): no controller meets the specs "
                "there on the template plants; relax those specs or reduce the uncertainty")
    worst = min(diag, key=lambda d: d["margin_db"] if d.get("margin_db") is not None else 0.0, default=None)
    where = ("" if worst is None else
             (f" best margin reached {worst['margin_db']:.4g} dB" if worst.get("margin_db") is not None
              else " failed") + f" ({worst['loop']} loop, {worst['spec']}, {worst['constraint']}"
             + ("" if worst.get("frequency_rad_s") is None else f" at {worst['frequency_rad_s']:.4g} rad/s") + ")")
    head = ("no feasible design found (not a proof of infeasibility: every bound is non-empty)"
            if status == "no_feasible_design_found" else "the best design found failed the classical verifier")
    return (head + ";" + where + "; try: more starts (n_starts), more rounds (max_rounds), a richer "
            "structure (real_poles, lead_lag, complex_zeros), a wider search box (search_box_decades), "
            "or relax the blocking spec")


def prefilter_seeds(pf: Structure, specs, n: int, seed: int) -> np.ndarray:
    """Prefilter starts around the -3 dB bandwidth of the lower tracking bound TL."""
    tr = [s for s in specs if s.kind == "tracking"][0]
    w = np.logspace(-3, 4, 400)
    mag = np.abs(np.asarray(tr.lower.freqresp(w)))
    wb = float(w[np.argmax(mag < mag[0] / np.sqrt(2))])
    rng = np.random.default_rng(seed + 17)
    out = []
    for _k in range(n):
        s = wb * 10 ** rng.uniform(-0.3, 0.5)
        out.append(pf.from_roots(None, [2 * s] * pf.n_real_zeros, [s * (1 + j) for j in range(pf.n_real_poles)],
                                 [(2 * s, 0.7)] * pf.n_complex_zeros, [(s, 0.7)] * pf.n_complex_poles))
    return np.asarray(out)


def _verifier_worst(ver: dict) -> dict:
    pts = []
    for part in [ver] + ([ver["discrete"]] if ver.get("discrete") else []):
        for s in part["specs"]:
            if not s["passed"] and s.get("worst_plant"):
                pts.append(s["worst_plant"]["parameters"])
        fu = part["stability"].get("first_unstable_plant")
        if fu:
            pts.append(fu["parameters"])
        st = part.get("step_envelope")
        if st and not st.get("passed", True) and st.get("worst_plant"):
            pts.append(st["worst_plant"]["parameters"])
    if not pts:
        return {}
    return {k: np.array([p[k] for p in pts], float) for k in pts[0]}


def _verifier_failures(ver: dict) -> list:
    out = []
    for part in [ver] + ([ver["discrete"]] if ver.get("discrete") else []):
        for s in part["specs"]:
            if not s["passed"]:
                out.append({"loop": part["loop"], "constraint": "verifier", "spec": s["name"],
                            "frequency_rad_s": s["worst_frequency_rad_s"], "margin_db": s["worst_margin_db"]})
        if not part["stability"]["all_stable"]:
            out.append({"loop": part["loop"], "constraint": "verifier", "spec": "stability (closed-loop poles)",
                        "frequency_rad_s": None, "margin_db": None})
        st = part.get("step_envelope")
        if st and not st.get("passed", True):
            out.append({"loop": part["loop"], "constraint": "verifier", "spec": "step_envelope",
                        "frequency_rad_s": None, "margin_db": st.get("worst_margin")})
    return out


def _dedupe(s: dict, n: int) -> dict:
    keys = list(s)
    arr = np.stack([np.asarray(s[k], float) for k in keys], -1)
    arr = np.unique(np.round(arr, 10), axis=0)[:n]
    return {k: arr[:, i] for i, k in enumerate(keys)}


def options_from_config(cfg, tune_table: dict | None = None) -> tuple[Structure, TuneOptions]:
    """Structure and options from a ``qftjax.config.ProblemConfig``'s ``[design.tune]`` table.
    The sampled loop tuned is the config's ``[loop]`` (``cfg.loop``): without an explicit
    ``discrete`` key the tuner is discretisation-aware exactly when the config has a ``[loop]``.
    The options carry the whole ``[verification]`` (seed, grid, step horizon; ``n_random`` as the
    default of ``n_verify_random``), so the tuner's verdict is the final verifier's."""
    from dataclasses import replace

    from optimize.structures import STRUCTURE_KEYS
    t = dict(cfg.tune if tune_table is None else tune_table)
    structure = Structure.from_dict({k: v for k, v in t.items() if k in STRUCTURE_KEYS}, "design.tune")
    want = t.pop("discrete", cfg.loop is not None)
    if want and cfg.loop is None:
        raise QFTInputError("design.tune.discrete", True, "tuning the sampled loop needs a [loop] section")
    t.setdefault("n_verify_random", cfg.verification.n_random)
    opts = TuneOptions.from_dict({k: v for k, v in t.items() if k not in STRUCTURE_KEYS})
    return structure, replace(opts, discrete=cfg.loop if want else None, verification=cfg.verification)


def tune_config(cfg, progress: bool = True, checkpoint=None) -> TuneResult:
    """Tune the problem of a loaded config (``qftjax.config.ProblemConfig``); ``checkpoint``: a
    file for the per-round state (resumed when it belongs to the same config)."""
    if cfg.tune is None:
        raise QFTInputError("design.tune", None, "the config has no [design.tune] table")
    structure, opts = options_from_config(cfg)
    return tune(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, structure, opts, progress=progress,
                reference=(cfg.controller, cfg.prefilter), checkpoint=checkpoint,
                checkpoint_key=f"{cfg.sha256}|{structure!r}|{opts!r}")


def tune_from_config(cfg, progress: bool = True, checkpoint=None) -> TuneResult:
    """Entry point of ``qftjax design``: the tuner builds its own templates and bounds per round
    (plus worst-case plants, and the effective sampled-loop templates)."""
    return tune_config(cfg, progress=progress, checkpoint=checkpoint)
