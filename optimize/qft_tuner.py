"""Automatic QFT loop shaping: minimise the controller's high-frequency gain against the bounds.

``tune(plant, specs, design_omegas, structure, options)`` runs rounds of

1. templates and bounds of the round's plant set (nominal, box vertices, Sobol points, plus the
   worst plants found so far), for the continuous and, if asked, the sampled 400 Hz loop;
2. min 20·log10(k_hf) s.t. bound margins at every design frequency, dense-grid spec margins for
   every template plant and nominal closed-loop stability (:mod:`optimize.solver`), from
   ``n_starts`` classical seeds in one vmapped batch;
3. the prefilter fit (:mod:`optimize.prefilter`);
4. the worst-case plant search over the box (:mod:`optimize.worst_case`) and the classical
   verifier ``qftjax.verify.verify``; violating plants are added to the template and the
   round repeats.

A design is accepted only when the verifier passes it (``TuneResult.passed``); otherwise the
result says the problem looks infeasible for the structure and names the blocking bounds.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from qftjax.verify import _bucket, verify
from qftjax.errors import QFTInputError
from qftjax.linear.tf import TransferFunction
from qftjax.uncertainty import concat_samples, n_samples
from optimize.constraints import _constraint_fn, build_problem, describe_violation
from optimize.loop import Discretisation, controller_tf
from optimize.prefilter import prefilter_bands, prefilter_tf, refine_prefilter, step_data
from optimize.seeding import classical_seeds
from optimize.solver import SolverOptions, make_solver
from optimize.structures import DEFAULT_PREFILTER, Structure, jitted
from optimize.worst_case import make_margin_fn, worst_case_search

_OPTION_KEYS = {"n_starts", "seed", "margin_db", "max_rounds", "n_sobol", "n_dense", "discrete", "rate_hz",
                "derivative_filter_hz", "delay_samples", "n_outer", "n_inner", "lbfgs_steps", "learning_rate",
                "n_verify_random", "worst_case_random", "prefilter", "prefilter_plants", "tracking_margin_db",
                "min_root_rad_s"}


@dataclass(frozen=True)
class TuneOptions:
    n_starts: int = 64
    seed: int = 0
    max_rounds: int = 4
    n_sobol: int = 8                        # template: nominal + vertices + n_sobol Sobol points
    n_dense: int = 120                      # dense grid points used while tuning
    discrete: Discretisation | None = None  # include the sampled loop (both loops are constrained)
    solver: SolverOptions = SolverOptions()
    n_verify_random: int = 1000
    worst_case_random: int = 256
    prefilter: Structure | None = DEFAULT_PREFILTER
    tracking_margin_db: float = 0.5         # TU/TL tightened by this in the joint solve
    prefilter_plants: int = 64             # fresh plants for the prefilter band and step fit
    min_root_rad_s: float | None = None    # lower bound on every tuned root/natural frequency (None: none)

    def __post_init__(self):
        if not (isinstance(self.n_starts, int) and self.n_starts >= 1):
            raise QFTInputError("design.tune.n_starts", self.n_starts, "an integer >= 1 (64 or more recommended)")
        if not (isinstance(self.max_rounds, int) and 1 <= self.max_rounds <= 20):
            raise QFTInputError("design.tune.max_rounds", self.max_rounds, "an integer 1..20")

    @classmethod
    def from_dict(cls, d: dict, field: str = "design.tune") -> "TuneOptions":
        """Options part of the ``[design.tune]`` table (structure keys are ignored here)."""
        from optimize.structures import _KEYS
        unknown = set(d) - _OPTION_KEYS - set(_KEYS)
        if unknown:
            k = sorted(unknown)[0]
            raise QFTInputError(f"{field}.{k}", d[k], f"allowed keys: {sorted(_OPTION_KEYS | set(_KEYS))}")
        kw, sk = {}, {}
        for k in ("n_starts", "seed", "max_rounds", "n_sobol", "n_dense", "n_verify_random", "worst_case_random",
                  "prefilter_plants"):
            if k in d:
                if isinstance(d[k], bool) or not isinstance(d[k], int) or d[k] < 0:
                    raise QFTInputError(f"{field}.{k}", d[k], "a non-negative integer")
                kw[k] = d[k]
        if "min_root_rad_s" in d:
            v = d["min_root_rad_s"]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v > 0):
                raise QFTInputError(f"{field}.min_root_rad_s", v, "a frequency > 0 rad/s")
            kw["min_root_rad_s"] = float(v)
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
            kw["discrete"] = Discretisation(float(d.get("rate_hz", 400.0)), float(d.get("derivative_filter_hz", 20.0)),
                                            int(d.get("delay_samples", 1)))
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
    status: str                               # "verified" | "infeasible" | "not_verified"
    best_per_start: list                      # 20·log10 k_hf per start of the last round (None: infeasible)
    rounds: list
    wall_time_s: float
    verification: dict | None
    initial_controller: TransferFunction
    diagnosis: list = field(default_factory=list)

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
                "search_time_s": getattr(self, "search_time_s", None), "verify_time_s": getattr(self, "verify_time_s", None), "verification": self.verification,
                "diagnosis": self.diagnosis,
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


def tune(plant, specs, design_omegas, structure: Structure, options: TuneOptions = TuneOptions(),
         progress: bool = True, initial_samples: dict | None = None, verify_result: bool = True,
         reference=None) -> TuneResult:
    """Tune ``structure`` for ``plant`` against ``specs`` at ``design_omegas`` (rad/s).
    ``reference = (controller, prefilter)`` (a given design, e.g. the config's hand design or the
    vehicle's current tuning in a retuning script) becomes one extra start when it fits the
    structure."""
    t0 = time.perf_counter()
    if structure.kind != "controller":
        raise QFTInputError("structure.kind", structure.kind, "tune a controller structure")
    samples = initial_samples if initial_samples is not None else template_samples(plant, options.n_sobol, options.seed)
    disc = options.discrete
    has_tracking = any(s.kind == "tracking" for s in specs)
    pf = options.prefilter if has_tracking else None
    nC = structure.n_params
    objective = lambda th: 20.0 * jnp.log10(structure.hf_gain(th[:nC]))
    cfn = _constraint_fn(structure, pf)
    key = (structure, pf, options.solver)
    if key not in _SOLVERS:  # one compiled solver per structure: sweeps and rounds reuse it
        _SOLVERS[key] = make_solver(objective, cfn, options.solver)
    solve, evaluate = _SOLVERS[key]
    seeds = classical_seeds(structure, plant.nominal(), design_omegas, options.n_starts, options.seed)
    if pf is not None:
        seeds = np.concatenate([seeds, prefilter_seeds(pf, specs, options.n_starts, options.seed)], -1)
    ref_theta = None if reference is None else reference_theta(structure, pf, *reference, specs, options.seed)
    if ref_theta is not None and np.all(np.isfinite(ref_theta)):  # the reference replaces the last (jittered) start
        seeds[-1] = np.clip(ref_theta, -12.0, 12.0)
    theta0 = seeds
    bounds = structure.bounds(options.min_root_rad_s)
    if pf is not None:
        bF = pf.bounds(options.min_root_rad_s)
        bounds = (np.concatenate([bounds[0], bF[0]]), np.concatenate([bounds[1], bF[1]]))
    rounds, best, F_theta, ver, t_verify = [], None, None, None, 0.0
    total = options.max_rounds * (options.solver.n_outer * options.solver.n_inner + options.solver.lbfgs_steps)
    bar = tqdm(total=total, desc=f"tuning {options.n_starts} starts", unit="it", disable=not progress, leave=False)
    init_theta = None
    loops = [None] if disc is None else [None, disc]
    for r in range(options.max_rounds):
        tr0 = time.perf_counter()
        # template plants padded to a bucket (16, 32, 64, ...): one compiled solver serves every
        # round (and every problem of a sweep) with the same bucket; a round that adds plants past
        # the bucket compiles once more
        n_cap = _bucket(n_samples(samples))
        problem = build_problem(structure, plant, specs, _pad(samples, n_cap), design_omegas, disc, options.n_dense, prefilter=pf,
                                tracking_margin_db=options.tracking_margin_db)

        def cb(n, f, c):
            bar.update(n)
            ok = c >= 0
            bar.set_postfix(round=r + 1, feasible=int(ok.sum()),
                            best_khf=f"{10 ** (np.min(f[ok]) / 20):.4g}" if ok.any() else "-")
        if init_theta is None:
            f0, c0 = evaluate(seeds, problem.data, problem.required)
            init_theta = seeds[int(np.argmax(c0))] if not np.any(c0 >= 0) else seeds[int(np.argmin(np.where(c0 >= 0, f0, np.inf)))]
        tb = time.perf_counter()
        theta, f, c = solve(theta0, problem.data, cb, bounds=bounds, required=problem.required)
        ts = time.perf_counter()
        feas = c >= 0
        i = int(np.argmin(np.where(feas, f, np.inf))) if feas.any() else int(np.argmax(c))
        best = theta[i]
        rec = {"round": r + 1, "n_template_plants": n_samples(samples), "n_feasible_starts": int(feas.sum()),
               "best_hf_gain": float(10 ** (f[i] / 20)), "best_min_margin_db": float(c[i]),
               "solver": dict(getattr(solve, "last_stats", {})),
               "reference_start": None if ref_theta is None else {"feasible": bool(feas[-1]),
                                                                 "hf_gain": float(10 ** (f[-1] / 20))}}
        if not feas.any():
            rec["blocking"] = describe_violation(problem, np.asarray(cfn(jnp.asarray(best), problem.data)) - problem.required)
            rounds.append(rec)
            break
        thC = best[:nC]
        C = controller_tf(structure, thC)
        if pf is not None:   # prefilter: band + step envelope on a fresh plant draw
            vs = concat_samples(samples, plant.box.sample(options.prefilter_plants + n_cap - n_samples(samples),
                                                          "uniform", seed=options.seed + 5 + r))
            bands = prefilter_bands(plant, structure, thC, specs, vs, design_omegas, disc)
            F_theta, bm, sm = refine_prefilter(pf, best[nC:], bands, step_data(plant, C, specs, vs, disc))
            best = np.concatenate([thC, F_theta])
            rec.update({"prefilter_band_margin_db": bm, "prefilter_step_margin": sm})
        tp = time.perf_counter()
        if r == 0:
            g, grids = make_margin_fn(plant, structure, specs, design_omegas, disc, options.n_dense)
        F_loops = tuple(None if pf is None else jitted(pf, "freqresp")(jnp.asarray(np.asarray(F_theta, np.float64)),
                                                                      jnp.asarray(w if d is None else np.asarray(d.warp(w))))
                        for w, d in zip(grids, loops))
        bad, _, worst = worst_case_search(plant, g, jnp.asarray(thC), F_loops, options.worst_case_random,
                                          seed=options.seed + r)
        rec["worst_case_margin_db"] = worst
        rec["timing_s"] = {"build": tb - tr0, "solve": ts - tb, "prefilter": tp - ts, "worst_case": time.perf_counter() - tp}
        ver = None
        if verify_result and (worst >= -1e-4 or r == options.max_rounds - 1):
            tv = time.perf_counter()
            F = None if pf is None else prefilter_tf(pf, F_theta)
            ver = verify(plant, C, F, specs, template_samples=samples, design_omegas=design_omegas,
                         n_random=options.n_verify_random, seed=options.seed,
                         discrete=None if disc is None else disc.to_verify()).to_json()
            t_verify += time.perf_counter() - tv
            rec["verifier_passed"] = bool(ver["passed"])
            vb = _verifier_worst(ver)
            bad = concat_samples(bad, vb) if (n_samples(bad) and vb) else (bad if n_samples(bad) else vb)
        n_bad = n_samples(bad) if bad and len(next(iter(bad.values()))) else 0
        rec["added_plants"] = 0 if (ver is not None and ver["passed"]) else min(n_bad, 8)
        rec["time_s"] = time.perf_counter() - tr0
        rounds.append(rec)
        if (ver is not None and ver["passed"]) or n_bad == 0 or r == options.max_rounds - 1:
            break
        samples = concat_samples(samples, _dedupe(bad, 8))
        order = np.argsort(np.where(feas, f, np.inf))
        theta0 = np.concatenate([theta[order[: options.n_starts // 2]], seeds[: options.n_starts - options.n_starts // 2]])
    bar.close()
    passed = bool(ver is not None and ver["passed"])
    status = "verified" if passed else ("infeasible" if rounds and rounds[-1]["n_feasible_starts"] == 0 else "not_verified")
    diag = rounds[-1].get("blocking", []) if rounds else []
    if ver is not None and not passed:
        diag = diag + _verifier_failures(ver)
    per_start = [float(v) if ok else None for v, ok in zip(f, c >= 0)]
    wall = time.perf_counter() - t0
    res = TuneResult(controller_tf(structure, best[:nC]), None if F_theta is None else prefilter_tf(pf, F_theta),
                     float(np.asarray(jitted(structure, "hf_gain")(jnp.asarray(np.asarray(best[:nC], np.float64))))),
                     structure, np.asarray(best[:nC]),
                     pf if F_theta is not None else None, F_theta, passed, status, per_start, rounds,
                     wall, ver, controller_tf(structure, init_theta[:nC]), diag)
    res.search_time_s = wall - t_verify
    res.verify_time_s = t_verify
    return res


def prefilter_seeds(pf: Structure, specs, n: int, seed: int) -> np.ndarray:
    """Prefilter starts around the -3 dB bandwidth of the lower tracking bound TL."""
    tr = [s for s in specs if s.kind == "tracking"][0]
    w = np.logspace(-3, 4, 400)
    mag = np.abs(np.asarray(tr.lower.freqresp(w)))
    wb = float(w[np.argmax(mag < mag[0] / np.sqrt(2))])
    rng = np.random.default_rng(seed + 17)
    out = []
    for k in range(n):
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


def _pad(s: dict, n: int) -> dict:
    """Repeat the nominal (first) sample up to ``n`` samples: fixed shapes, one compilation."""
    k = n - n_samples(s)
    return s if k <= 0 else {name: np.concatenate([np.asarray(v), np.repeat(np.asarray(v)[:1], k)]) for name, v in s.items()}


def _dedupe(s: dict, n: int) -> dict:
    keys = list(s)
    arr = np.stack([np.asarray(s[k], float) for k in keys], -1)
    arr = np.unique(np.round(arr, 10), axis=0)[:n]
    return {k: arr[:, i] for i, k in enumerate(keys)}


def options_from_config(cfg, tune_table: dict | None = None) -> tuple[Structure, TuneOptions]:
    """Structure and options from a ``qftjax.config.ProblemConfig``'s ``[design.tune]`` table.
    Without an explicit ``discrete`` key the tuner is discretisation-aware exactly when the
    config verifies the sampled loop (``[verification.discrete]``), with its rate and filter."""
    from optimize.structures import _KEYS
    t = dict(cfg.tune if tune_table is None else tune_table)
    structure = Structure.from_dict({k: v for k, v in t.items() if k in _KEYS}, "design.tune")
    vd = cfg.verification.discrete
    if "discrete" not in t and vd is not None:
        t["discrete"] = True
        t.setdefault("rate_hz", float(vd.get("rate_hz", 400.0)))
        if vd.get("derivative_filter_hz") is not None:
            t.setdefault("derivative_filter_hz", float(vd["derivative_filter_hz"]))
        t.setdefault("delay_samples", int(vd.get("computation_delay_samples", 1)))
    t.setdefault("n_verify_random", cfg.verification.n_random)
    return structure, TuneOptions.from_dict({k: v for k, v in t.items() if k not in _KEYS})


def tune_config(cfg, progress: bool = True) -> TuneResult:
    """Tune the problem of a loaded config (``qftjax.config.load_config``)."""
    if cfg.tune is None:
        raise QFTInputError("design.tune", None, "the config has no [design.tune] table")
    structure, opts = options_from_config(cfg)
    return tune(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, structure, opts, progress=progress,
                reference=(cfg.controller, cfg.prefilter))


def tune_from_config(cfg, template=None, bounds=None, progress: bool = True) -> TuneResult:
    """Entry point of ``qftjax design``. ``template``/``bounds`` (the design command's, for the
    continuous loop on the config's template) are accepted but not used: the tuner builds its own
    per round (plus worst-case plants, and the effective sampled-loop templates)."""
    del template, bounds
    return tune_config(cfg, progress=progress)
