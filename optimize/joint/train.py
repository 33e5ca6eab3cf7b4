"""The joint tuning loop: optax (clipped Adam with a warm-up + cosine schedule) on the flight
losses, each update of the QFT design projected back inside the QFT bounds (so every iterate
satisfies them), validation with early stopping on held-out flights and the classical verifier,
atomic checkpoints and bit-for-bit resume, test evaluation.

Batches are a pure function of (training seed, step, case), so the RNG position is the step
counter: a resumed run replays exactly what the uninterrupted run would have done.
"""
from __future__ import annotations

import pickle
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, cast

import jax
import jax.numpy as jnp
import numpy as np
import optax

from optimize.joint import flights as fl
from optimize.joint import loss as ls
from optimize.joint import params as pm
from optimize.joint import qft as qf
from optimize.joint.config import TuningConfig
from optimize.structures import PAPER_CONTROLLER
from sims.scenarios import build_stacks

CHECKPOINT = "checkpoint.pkl"


@dataclass
class Problem:
    """Everything a run fixes before its first step (rebuilt identically on resume)."""

    study: Any
    tcfg: TuningConfig
    template: pm.JointTemplate
    theta0: dict
    constraint: qf.QFTConstraint
    samples: dict
    start_note: str
    start_verdict: dict
    train_geos: list
    eval_geos: list
    arducopter: Any
    omega_max: float


def optimizer(t: TuningConfig):
    """The optax optimiser of ``[tuning]``: global-norm clipping, then Adam on the warm-up +
    cosine (or constant) learning-rate schedule over ``steps``."""
    if t.schedule == "cosine":
        sched = optax.warmup_cosine_decay_schedule(0.0 if t.warmup_steps else t.learning_rate, t.learning_rate,
                                                   max(t.warmup_steps, 1), max(t.steps, t.warmup_steps + 1),
                                                   end_value=0.1 * t.learning_rate)
    else:
        sched = optax.join_schedules([optax.linear_schedule(0.0, t.learning_rate, max(t.warmup_steps, 1)),
                                      optax.constant_schedule(t.learning_rate)], [max(t.warmup_steps, 1)])
    return optax.chain(optax.clip_by_global_norm(t.clip_norm), optax.adam(sched))


def position_with_integral(position, fuzzy_cfg, mass_kg):
    """The fuzzy position controller with the integral path on (config gains, or the
    [RECON] defaults where the config has none; the config's clamps, whose x/y default the study
    resolved from its [vehicle] and [wind])."""
    from sims.controllers.fuzzy_position import FuzzyAxisConfig
    sc = [FuzzyAxisConfig.output_scale(a, mass_kg) for a in pm.AXES]
    axes = [getattr(fuzzy_cfg, a) for a in pm.AXES]
    ki = [(ax.integral_gain or pm.DEFAULT_INTEGRAL_GAIN[a]) * s for a, ax, s in zip(pm.AXES, axes, sc)]
    lim = [ax.integral_limit * s for ax, s in zip(axes, sc)]
    return replace(position, ki=jnp.asarray(ki, jnp.float64), i_limit=jnp.asarray(lim, jnp.float64))


def build_problem(study, tcfg: TuningConfig, start=None, progress=False) -> Problem:
    """Start design, template, θ0, QFT constraint and flight geometries. ``start`` =
    (controller, prefilter, note, verdict) from a checkpoint (skips the start search)."""
    samples = qf.template_samples(study.problem.plant, tcfg.n_sobol, 0)
    if start is None:
        start = qf.start_design(study, tcfg.qft_start, samples, progress)
    C, F, note, verdict = start
    s0 = study.with_design(C, F)
    stacks, _ = build_stacks(s0)
    q = stacks["qft_fuzzy"]
    pos = q.position
    if tcfg.position_integral and pos.ki is None:
        pos = position_with_integral(pos, study.fuzzy, study.fuzzy.mass_kg)
    if tcfg.acceleration_feedforward and pos.ff is None:
        pos = replace(pos, ff=jnp.full(3, pm.DEFAULT_FEEDFORWARD, jnp.float64),
                      ff_mass_kg=jnp.asarray(study.fuzzy.mass_kg, jnp.float64))
    theta0, pf = pm.initial_theta(pos, C, F, tcfg.position_integral,
                                  None if pos.ki is None else np.asarray(pos.ki),
                                  np.asarray(pos.ff) if tcfg.acceleration_feedforward else None,
                                  np.asarray(pos.i_limit) if tcfg.tune_integral_limit else None)
    template = pm.JointTemplate(pos, q.attitude, PAPER_CONTROLLER, pf, study.fuzzy.mass_kg,
                                tcfg.position_integral, tcfg.acceleration_feedforward,
                                tcfg.tune_integral_limit)
    con = qf.QFTConstraint.build(study, PAPER_CONTROLLER, pf, samples, tcfg.constraint_margin_db)
    if tcfg.qft != "fixed":      # the start itself inside the bounds with the extra margin
        thq = np.asarray(template.qft_theta(theta0))
        thq, rec = con.project(thq, thq, qft_free_mask(theta0, tcfg.qft))
        note = note + f"; projected inside the bounds ({rec['method']}, min margin {rec['min_margin_db']:+.3f} dB)" \
            if rec["method"] != "none" else note
        theta0 = with_qft_theta(theta0, thq)
        kept = con.kept_at(thq)
        if kept is not con:
            low = int(np.sum(kept.extra < con.extra))
            note += f"; {low} bound entries keep the start's margin (below the extra {tcfg.constraint_margin_db:g} dB)"
            con = kept
    train = [fl.geometry(study, n, tcfg.train_duration_s) for n in tcfg.train_scenarios]
    evals = [fl.geometry(study, n) for n in fl.EVAL_CASES]
    om = float(study.vehicle.nominal_dict()["omega_max"])
    return Problem(study, tcfg, template, theta0, con, samples, note, verdict, train, evals,
                   stacks["arducopter"], om)


# ----------------------------------------------------------------------------- compiled pieces
_FN: dict = {}


def case_loss(P: Problem, stack, params, wind, ref_tab, dist, key, onset, is_dist, cfg, axis):
    """One training case: fly ``stack``; returns (aggregated loss, (mean of each loss term, the
    rollout result)). Also timed by ``experiments/benchmarks/sim_throughput.py``."""
    res = fl.fly(stack, params, wind, ref_tab, dist, key, cfg, P.study.sensors, fl.navigation_of(P.study))
    om = jnp.broadcast_to(P.omega_max, (params.batch_size,))
    terms = ls.sample_terms(res, cfg, onset, is_dist, axis, om, P.tcfg.tilt_limit_deg, P.tcfg.position_measure)
    per = ls.sample_loss(terms, P.tcfg.weights)
    agg = ls.aggregate(per, P.tcfg.aggregation, P.tcfg.cvar_alpha, P.tcfg.worst_k)
    return agg, ({k: jnp.mean(v) for k, v in terms.items()}, res)


def grad_fn(P: Problem, geo):
    """Jitted (θ, flights...) -> ((aggregate loss, term means), dθ) for one SimConfig."""
    key = ("grad", id(P), geo.cfg, geo.disturbed_axis)
    if key not in _FN:
        def f(theta, params, wind, ref_tab, dist, k, onset, is_dist):
            def L(th):
                agg, (terms, _) = case_loss(P, P.template.stack(th), params, wind, ref_tab, dist, k,
                                             onset, is_dist, geo.cfg, geo.disturbed_axis)
                return agg, terms
            return jax.value_and_grad(L, has_aux=True)(theta)
        _FN[key] = jax.jit(f)
    return _FN[key]


def eval_fn(P: Problem, geo):
    """Jitted forward (stack, flights...) -> (aggregate loss, RolloutResult) for one SimConfig."""
    key = ("eval", id(P), geo.cfg, geo.disturbed_axis)
    if key not in _FN:
        def f(stack, params, wind, ref_tab, dist, k, onset, is_dist):
            agg, (_, res) = case_loss(P, stack, params, wind, ref_tab, dist, k, onset, is_dist,
                                       geo.cfg, geo.disturbed_axis)
            return agg, res
        _FN[key] = jax.jit(f)
    return _FN[key]


def case_args(fs: fl.FlightSet):
    """The flight arguments of :func:`grad_fn` / :func:`eval_fn` for a flight set."""
    g = fs.geo
    onset = jnp.asarray(1e9 if g.onset_s is None else g.onset_s, g.cfg.jdtype)
    is_dist = jnp.asarray(1.0 if g.name.startswith("disturbance") else 0.0, g.cfg.jdtype)
    return fs.params, fs.wind, g.ref_tab, g.dist, fs.key, onset, is_dist


def train_batches(P: Problem, step: int) -> list:
    t = P.tcfg
    s = step if t.fresh_batches else 0
    return [fl.draw(P.study, g, t.train_plants, t.train_wind, fl.sub_seed(t.seed_train, s, i))
            for i, g in enumerate(P.train_geos)]


def eval_sets(P: Problem, split: str) -> list:
    t = P.tcfg
    base = t.seed_validation if split == "validation" else t.seed_test
    n_p = t.validation_plants if split == "validation" else t.test_plants
    n_w = t.validation_wind if split == "validation" else t.test_wind
    return [fl.draw(P.study, g, n_p, n_w, fl.sub_seed(base, i)) for i, g in enumerate(P.eval_geos)]


def evaluate(P: Problem, stack, sets) -> tuple[float, dict]:
    """(summed aggregate loss, exact metrics per case) of a stack on flight sets."""
    total, out = 0.0, {}
    for fs in sets:
        agg, res = eval_fn(P, fs.geo)(stack, *case_args(fs))
        total += float(agg)
        out[fs.geo.name] = dict(ls.flight_metrics(res, fs.geo), loss=float(agg), seed=fs.seed)
    return total, out


def qft_free_mask(theta, mode: str) -> np.ndarray:
    """Which entries of θ_qft = [controller θ, prefilter θ] ``[tuning] qft`` tunes: "tune" all,
    "prefilter" the prefilter's, "fixed" none."""
    nC, nF = theta["qft"]["controller"].shape[0], theta["qft"]["prefilter"].shape[0]
    return np.concatenate([np.full(nC, mode == "tune"), np.full(nF, mode in ("tune", "prefilter"))])


def with_qft_theta(theta, thq):
    """θ with its QFT part replaced by the vector ``thq`` ([controller θ, prefilter θ])."""
    nC = theta["qft"]["controller"].shape[0]
    thq = jnp.asarray(thq, jnp.float64)
    return {**theta, "qft": {"controller": thq[:nC], "prefilter": thq[nC:]}}


def qft_gradients(flight: dict, mode: str) -> dict:
    """QFT part of the flight gradient with the parts ``mode`` keeps fixed zeroed (zero gradient:
    clipped Adam then leaves them exactly): "tune" none, "prefilter" the controller, "fixed"
    controller and prefilter."""
    dC, dF = flight["controller"], flight["prefilter"]
    if mode in ("fixed", "prefilter"):
        dC = jnp.zeros_like(dC)
    if mode == "fixed":
        dF = jnp.zeros_like(dF)
    return {"controller": dC, "prefilter": dF}


def train_step(P: Problem, theta, step: int):
    """Training loss, term means and flight gradient at θ."""
    grads, loss, terms = None, 0.0, {}
    for fs in train_batches(P, step):
        (agg, tm), g = grad_fn(P, fs.geo)(theta, *case_args(fs))
        loss += float(agg)
        terms[fs.geo.name] = {k: float(v) for k, v in tm.items()}
        grads = g if grads is None else jax.tree_util.tree_map(jnp.add, grads, g)
    grads = cast(dict, grads)  # summed over the training batches (one per training geometry)
    grads = {**grads, "qft": qft_gradients(grads["qft"], P.tcfg.qft)}
    return loss, terms, grads


def projected_update(P: Problem, theta, theta_new):
    """θ_new with its QFT part projected inside the bounds (the nearest point of the feasible
    set; ``theta``, the current iterate, is feasible). Returns (θ, projection record)."""
    if P.tcfg.qft == "fixed":
        return theta_new, {"method": "none"}
    thq, rec = P.constraint.project(np.asarray(P.template.qft_theta(theta_new)),
                                    np.asarray(P.template.qft_theta(theta)), qft_free_mask(theta, P.tcfg.qft))
    return with_qft_theta(theta_new, thq), rec


# ----------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: Path, state: dict, config_hash: str = "") -> None:
    """Atomic (a temporary file, fsynced, renamed over ``path``) and checked: a
    :mod:`qftjax.integrity` record carrying the pickle's sha256, the version and ``config_hash``."""
    from qftjax import integrity
    payload = pickle.dumps(jax.tree_util.tree_map(np.asarray, state), protocol=4)
    integrity.write_record(path, payload, kind="joint", config_hash=config_hash)
    from qftjax.testhooks import pause_after_checkpoint
    pause_after_checkpoint("joint")


def load_checkpoint(path: Path, config_hash: str | None = "") -> dict | None:
    """The checkpoint's state; None when there is none. Raises
    :class:`qftjax.integrity.InvalidRecord` when it fails its check (``config_hash=None``: any
    config, for inspection)."""
    from qftjax import integrity
    path = Path(path)
    if not path.is_file():
        return None
    payload = integrity.read_record(path, kind="joint", config_hash=config_hash)
    try:
        return pickle.loads(payload)
    except Exception as exc:   # intact bytes this code cannot load (e.g. a class that moved)
        raise integrity.InvalidRecord(path, "unparsable", f"unloadable pickle ({exc!r})") from None


def load_valid_checkpoint(path: Path, config_hash: str) -> dict | None:
    """:func:`load_checkpoint`, with a checkpoint that fails its check reported in one line and
    moved aside (None: the tuning starts over)."""
    from qftjax import integrity
    try:
        return load_checkpoint(path, config_hash)
    except integrity.InvalidRecord as err:
        integrity.discard(err, "joint-tuning checkpoint", "tuning from step 0")
        return None


def np_tree(t):
    """A pytree with numpy leaves (checkpoints)."""
    return jax.tree_util.tree_map(lambda a: np.array(a), t)


def jnp_tree(t):
    """A pytree with JAX leaves (from a checkpoint)."""
    return jax.tree_util.tree_map(jnp.asarray, t)


# ----------------------------------------------------------------------------- the loop
def validate(P: Problem, theta, sets) -> dict:
    """Validation loss on held-out flights and the verifier's verdict of θ's attitude design."""
    v, metrics = evaluate(P, P.template.stack(theta), sets)
    C, F = pm.design_values(theta, P.template)
    ver = qf.summary(qf.verify_design(P.study, C, F, P.samples))
    return {"loss": v, "verified": ver["passed"], "metrics": metrics}


def stop_reason(t: TuningConfig, st: dict, elapsed_s: float) -> str | None:
    """Why the loop stops after this step (None: it goes on): ``patience`` validations in a row
    without a better verified validation loss (early stopping), or ``budget_s`` that the next
    step (at the mean time per step so far, validations included) would overrun."""
    if t.patience:
        b = st["best"]
        since = [v for v in st["validation"] if b is None or v["step"] > b["step"]]
        if len(since) >= t.patience:
            return f"early stopping: {len(since)} validations without a better verified one"
    if t.budget_s is not None and st["step"] > 0:
        per = elapsed_s / st["step"]
        if elapsed_s + per > t.budget_s:
            return f"wall-time budget: {elapsed_s:.0f} s of {t.budget_s:g} s used, {per:.1f} s per step"
    return None


def run(P: Problem, ckpt_path: Path, resume: bool, progress: bool = True, stop_after: int | None = None,
        extra: dict | None = None, config_hash: str = "") -> dict:
    """Optimise from θ0 (or the checkpoint, checked against ``config_hash``); returns the state
    at the end (see keys)."""
    from tqdm.auto import tqdm
    t = P.tcfg
    opt = optimizer(t)
    st = load_valid_checkpoint(ckpt_path, config_hash) if resume else None
    if st is None:
        theta = P.theta0
        st = {"step": 0, "theta": np_tree(theta), "opt_state": np_tree(opt.init(theta)),
              "history": [], "validation": [],
              "best": None, "elapsed_s": 0.0, "seeds": t.seeds}
    st.update(extra or {})
    theta = jnp_tree(st["theta"])
    opt_state = jnp_tree(st["opt_state"])
    val_sets = eval_sets(P, "validation")
    t_start = time.perf_counter() - float(st["elapsed_s"])
    bar = tqdm(total=t.steps, initial=st["step"], desc="joint tuning", disable=not progress, leave=False)

    def do_validation(step):
        v = validate(P, theta, val_sets)
        st["validation"].append({"step": step, "loss": v["loss"], "verified": v["verified"],
                                 "metrics": v["metrics"]})
        b = st["best"]
        if v["verified"] and (b is None or v["loss"] < b["loss"]):
            st["best"] = {"step": step, "loss": v["loss"], "theta": np_tree(theta)}
    st.setdefault("stopped", None)
    while st["step"] < t.steps and st["stopped"] is None:
        step = st["step"]
        if step % t.validation_every == 0 and not any(h["step"] == step for h in st["validation"]):
            do_validation(step)
        gmin = P.constraint.min_margin_db(P.template.qft_theta(theta))
        loss, terms, grads = train_step(P, theta, step)
        updates, opt_state = opt.update(grads, opt_state, theta)
        theta, proj = projected_update(P, theta, optax.apply_updates(theta, updates))
        gnorm = float(optax.global_norm(grads))
        st["history"].append({"step": step, "loss": loss, "min_qft_margin_db": gmin, "grad_norm": gnorm,
                              "projection": proj, "terms": terms})
        st["step"] = step + 1
        st.update(theta=np_tree(theta), opt_state=np_tree(opt_state),
                  elapsed_s=time.perf_counter() - t_start)
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.4g}", qft_margin=f"{gmin:+.2f}dB",
                        val=f"{st['validation'][-1]['loss']:.4g}" if st["validation"] else "-")
        st["stopped"] = stop_reason(t, st, time.perf_counter() - t_start)
        if st["step"] % t.checkpoint_every == 0 or st["step"] == t.steps or st["stopped"]:
            save_checkpoint(ckpt_path, st, config_hash)
        if stop_after is not None and st["step"] >= stop_after:
            bar.close()
            return st
    if not any(h["step"] == st["step"] for h in st["validation"]):
        do_validation(st["step"])
        st["elapsed_s"] = time.perf_counter() - t_start
        save_checkpoint(ckpt_path, st, config_hash)
    bar.close()
    return st
