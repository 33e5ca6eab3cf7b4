"""``tune_study``: one joint tuning run from a study to its outputs."""
from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from optimize.joint import params as pm
from optimize.joint import qft as qf
from optimize.joint import report as rp
from optimize.joint import train as tr
from optimize.joint.config import TuningConfig, tuning_config
from qftjax.errors import QFTInputError

REQUIRED_REDUCTION = 0.30       # position AAD at least 30 % below the untuned stack


def _start_from(st: dict | None):
    if st is None or "start" not in st:
        return None
    from qftjax.linear.tf import TransferFunction
    s = st["start"]
    return (TransferFunction(np.asarray(s["C"][0]), np.asarray(s["C"][1])),
            TransferFunction(np.asarray(s["F"][0]), np.asarray(s["F"][1])), s["note"], s["verdict"])


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + f".tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def json_text(data) -> str:
    """Indented JSON; numpy values become lists/floats, inf/NaN become null."""
    import json

    def default(o):
        if hasattr(o, "__array__"):
            return np.asarray(o).tolist()
        if isinstance(o, Path):
            return str(o)
        return repr(o)

    def finite(o):
        if isinstance(o, float):
            return o if np.isfinite(o) else None
        if isinstance(o, dict):
            return {str(k): finite(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [finite(v) for v in o]
        return o
    return json.dumps(finite(json.loads(json.dumps(data, default=default))), indent=2) + "\n"


def _headline(metrics: dict) -> dict:
    sq, gm = metrics.get("square", {}), metrics.get("disturbance_gimbal", {})
    return {"position_aad_m": sq.get("position_aad_m"), "attitude_aad_deg": sq.get("attitude_aad_deg"),
            "position_aad_est_m": sq.get("position_aad_est_m"),
            "navigation_error_m": sq.get("navigation_error_m"),
            "hanging_mass_peak_deg": gm.get("hanging_mass_peak_deg"),
            "attenuation_time_s": gm.get("attenuation_time_s"), "cases": metrics}


def structure_label(tcfg) -> str:
    """What was tuned, in words (the additions to the paper's structure are [RECON])."""
    extra = [n for n, on in (("position-loop integral" + (" (clamps tuned)" if tcfg.tune_integral_limit else ""),
                              tcfg.position_integral),
                             ("reference-acceleration feedforward", tcfg.acceleration_feedforward)) if on]
    base = "paper structure" + (f" + {' + '.join(extra)} [RECON]" if extra else " (PD-like fuzzy, no integral)")
    qft = {"tune": "QFT controller and prefilter tuned under the bounds",
           "fixed": "QFT design kept (the verified start)",
           "prefilter": "QFT controller kept, prefilter tuned under the tracking bounds"}[tcfg.qft]
    return f"{base}; {qft}"


def requirements(test: dict, passed: bool, history: list | None = None) -> dict:
    """The tuning's required results, each True/False (None: not measurable): estimate-based
    position AAD (the headline) and attitude AAD below ArduCopter's on the test flights, the
    hanging-mass peak ≤ 20° and recovery ≤ 1.0 s (to max(10 % of the peak, 1°)), the flown design
    verified, and every iterate inside the QFT bounds (min_qft_margin_db ≥ 0 on every step)."""
    u, t, a = test["untuned"], test["tuned"], test["arducopter"]
    def lt(x, y):
        return None if x is None or y is None else bool(x < y)
    red = None if u["position_aad_m"] in (None, 0) or t["position_aad_m"] is None else \
        1.0 - t["position_aad_m"] / u["position_aad_m"]
    return {"position_aad_reduction_vs_untuned": red,
            "position_30pct_below_untuned": None if red is None else bool(red >= REQUIRED_REDUCTION),
            "position_below_arducopter": lt(t["position_aad_m"], a["position_aad_m"]),
            # what a flight log can show (estimate vs reference); position_aad_m cannot fall far below
            # the navigation error (|estimate − truth|) of a stack that tracks its estimate
            "position_estimate_below_arducopter": lt(t.get("position_aad_est_m"), a.get("position_aad_est_m")),
            "navigation_error_m": t.get("navigation_error_m"),
            "attitude_below_arducopter": lt(t["attitude_aad_deg"], a["attitude_aad_deg"]),
            "hanging_mass_peak_le_20deg": (None if t["hanging_mass_peak_deg"] is None
                                           else bool(t["hanging_mass_peak_deg"] <= 20.0)),
            "recovery_le_1s": None if t["attenuation_time_s"] is None else bool(t["attenuation_time_s"] <= 1.0),
            "verifier_passed": bool(passed),
            "every_iterate_within_qft_bounds": None if not history else
            bool(min(h["min_qft_margin_db"] for h in history) >= 0.0)}


def tune_study(study, out_dir, progress: bool = True, resume: bool = False, steps: int | None = None,
               tuning: TuningConfig | None = None, stop_after: int | None = None, plots: bool = True) -> dict:
    """Run the study's ``[tuning]`` (``tuning`` overrides it; ``steps`` overrides its step count);
    write ``tuning.json``, ``tuned.toml`` and plots to ``out_dir``; returns the tuning.json dict.
    ``resume`` continues from ``out_dir/checkpoint.pkl`` (same config required). ``stop_after``
    stops after that many steps with the checkpoint written (tests). Needs JAX's 64-bit mode,
    which the caller switches on (``qftjax.enable_x64()``; the ``qftjax`` command does)."""
    import qftjax
    qftjax.require_x64("optimize.joint.tune_study")
    t0 = time.perf_counter()
    tcfg = tuning or tuning_config(study)
    if steps is not None:
        tcfg = replace(tcfg, steps=int(steps))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / tr.CHECKPOINT
    from qftjax import integrity
    chash = integrity.config_digest(f"{study.sha256}|{tcfg!r}")
    try:
        prev = tr.load_checkpoint(ckpt, chash) if resume else None
    except integrity.InvalidRecord as err:
        if err.code == "config":          # intact, of another config: refused, never overwritten
            raise QFTInputError("--resume", str(ckpt), "a checkpoint of the same config and [tuning] "
                                                       "(this one differs)") from None
        integrity.discard(err, "joint-tuning checkpoint", "tuning from step 0")   # corrupt, older version
        prev = None
    if prev is not None and (prev.get("config_sha256") != study.sha256 or prev.get("tuning") != repr(tcfg)):
        raise QFTInputError("--resume", str(ckpt), "a checkpoint of the same config and [tuning] (this one differs)")
    P = tr.build_problem(study, tcfg, _start_from(prev), progress=progress)
    if prev is None:           # first checkpoint carries the start design (no QFT tuner on resume)
        C, F = pm.design_values(P.theta0, P.template)
        start = {"C": [C.num.tolist(), C.den.tolist()], "F": [F.num.tolist(), F.den.tolist()],
                 "note": P.start_note, "verdict": P.start_verdict}
    else:
        start = prev["start"]
    extra = {"start": start, "config_sha256": study.sha256, "tuning": repr(tcfg)}
    st = tr.run(P, ckpt, resume=prev is not None, progress=progress, stop_after=stop_after, extra=extra,
                config_hash=chash)
    if stop_after is not None and st["step"] < tcfg.steps:
        return {"interrupted_at_step": st["step"]}
    return _finish(P, st, out, t0, plots)


def _finish(P, st, out: Path, t0: float, plots: bool) -> dict:
    from qftjax.config import parse_toml
    from sims.scenarios import build_stacks
    from sims.study import parse_study
    study, tcfg = P.study, P.tcfg
    best = st["best"]
    theta = tr.jnp_tree(best["theta"]) if best is not None else P.theta0
    C, F = pm.design_values(theta, P.template)
    ver = qf.verify_design(study, C, F, P.samples)
    passed = bool(qf.summary(ver)["passed"])
    test_sets = tr.eval_sets(P, "test")
    untuned_stack = build_stacks(study)[0]["qft_fuzzy"]
    _, m_u = tr.evaluate(P, untuned_stack, test_sets)
    _, m_s = tr.evaluate(P, P.template.stack(P.theta0), test_sets)
    _, m_t = tr.evaluate(P, P.template.stack(theta), test_sets)
    _, m_a = tr.evaluate(P, P.arducopter, test_sets)
    test = {"untuned": _headline(m_u), "start": _headline(m_s), "tuned": _headline(m_t),
            "arducopter": _headline(m_a),
            "definitions": "test-set means over samples with status ok, on the full square mission in wind: "
                           "position_aad_est_m (the headline) = mean |navigation estimate - reference| "
                           "(Euclidean; what the position loop controls and a flight log records), "
                           "position_aad_m = mean |true position - reference|, navigation_error_m = mean "
                           "|estimate - true position| (the floor of position_aad_m for a stack that tracks "
                           "its estimate), attitude_aad_deg = mean |roll, pitch - setpoint|; "
                           "hanging_mass_peak_deg = peak disturbed-axis attitude "
                           "error and attenuation_time_s = first time after the peak below max(10 % of "
                           "peak, 1 deg), hanging mass on the gimbal. untuned = the config's stack as "
                           "flown by simulate; start = the tuning's start (config fuzzy + start QFT design)"}
    text = rp.tuned_toml(study, theta, P.template)
    parse_study(parse_toml(text, "tuned.toml"), text=text, source="tuned.toml")   # ready for simulate/run
    _write_text(out / "tuned.toml", text)
    if plots:
        before = P.template.position_controller(P.theta0)
        after = P.template.position_controller(theta)
        rp.plot_losses(out / "loss_curves.png", st["history"], st["validation"])
        rp.plot_memberships(out / "membership_functions.png", before, after)
        ranges = {a: (getattr(study.fuzzy, a).error_range_m, getattr(study.fuzzy, a).rate_range_m_s) for a in pm.AXES}
        rp.plot_surfaces(out / "control_surfaces.png", before, after, ranges)
    result = {
        "config": {"source": study.source, "sha256": study.sha256, "name": study.name},
        "tuning": {k: (v if not hasattr(v, "__dataclass_fields__") else vars(v)) for k, v in vars(tcfg).items()},
        "structure": {"position_integral": tcfg.position_integral,
                      "tune_integral_limit": tcfg.tune_integral_limit,
                      "acceleration_feedforward": tcfg.acceleration_feedforward,
                      "qft": tcfg.qft,
                      "label": structure_label(tcfg)},
        "seeds": tcfg.seeds,
        "start": {"note": P.start_note, "verdict": P.start_verdict, "parameters": pm.describe(P.theta0, P.template)},
        "final": {"step": None if best is None else best["step"],
                  "validation_loss": None if best is None else best["loss"],
                  "parameters": pm.describe(theta, P.template),
                  "note": "best verified validation iterate (early stopping); every validation step is verified"
                          if best is not None else "no verified iterate: NOT a result"},
        "history": st["history"], "validation": st["validation"],
        "test": test, "verification": {**qf.summary(ver), "passed": passed},
        "requirements": requirements(test, passed, st["history"]),
        "stopped": st.get("stopped"),
        "wall_time_s": float(st["elapsed_s"]) + 0.0, "finish_wall_time_s": time.perf_counter() - t0,
        "budget_note": f"training: {len(P.train_geos)} free-flight windows of {tcfg.train_duration_s} s "
                       f"({', '.join(tcfg.train_scenarios)}), {tcfg.train_plants}x{tcfg.train_wind} samples each "
                       f"per step; validation/test: full square mission and gimbal hanging mass",
    }
    _write_text(out / "tuning.json", json_text(result))
    return result
