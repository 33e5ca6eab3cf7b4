"""``report.json`` of a run, every number taken from the stages' results (nothing typed in but the
paper's published flight figures, which are labelled as such)."""
from __future__ import annotations

import numpy as np

from experiments.output import json_ready
from experiments.report.failures import failure_headline, section_status

# The paper's flight results [PAPER]: square mission outdoors in 15 +- 5 km/h wind, five flights
# per controller; hanging-mass test on the gimbal. Its per-axis tables (3 and 4) did not survive
# in our copy (see sims/configs/reconstruction.md), so only these aggregates exist.
PAPER = {"attitude_aad_deg": {"qft": 0.51, "arducopter": 1.28},
         "position_aad_m": {"qft": 0.66, "arducopter": 1.05},
         "disturbance_peak_deg": 20.0, "disturbance_recovery_s": 1.0,
         "source": "paper flight data (5 square flights per controller outdoors, 15 +- 5 km/h wind; hanging "
                   "mass on the gimbal, 6 runs): aggregates from the text, per-axis Tables 3-4 lost"}


def _mean(v):
    if v is None:
        return None
    a = np.asarray(v, float)
    return float(np.mean(a)) if a.size and np.all(np.isfinite(a)) else None


def _case(sim: dict | None, case: str | None = None) -> dict:
    cases = (sim or {}).get("cases") or {}
    if not cases:
        return {}
    return cases.get(case) if case else next(iter(cases.values()))


def paper_comparison(square: dict | None) -> dict:
    """QFT-fuzzy vs ArduCopter on the square mission in wind (the stage's fixed flights), beside
    the paper's flight data. Position AAD (headline): mean over x, y, z of the per-axis mean
    |navigation estimate − reference| — what the position loop controls and what the paper's
    flight logs could record — with the true-position AAD (|pos − ref|) and the navigation floor
    (|estimate − pos|, which a true-position AAD of a stack tracking its estimate cannot go far
    below) beside it; without a navigation model the true position is the headline. Attitude AAD:
    mean over roll, pitch of mean |angle − setpoint|."""
    c = _case(square)
    q, a = c.get("qft_fuzzy") or {}, c.get("arducopter") or {}

    def block(key, paper_key, axes):
        out = {"qft": _mean(q.get(key)), "arducopter": _mean(a.get(key)),
               "paper_qft": PAPER[paper_key]["qft"], "paper_arducopter": PAPER[paper_key]["arducopter"],
               "per_axis": {st: (dict(zip(axes, m[key])) if m.get(key) is not None else None)
                            for st, m in (("qft", q), ("arducopter", a))}}
        return out
    att = block("att_aad_deg", "attitude_aad_deg", ("roll", "pitch"))
    est = q.get("pos_aad_est_m") is not None
    pos = block("pos_aad_est_m" if est else "pos_aad_m", "position_aad_m", ("x", "y", "z"))
    pos["measure"] = "estimate" if est else "true"
    true = block("pos_aad_m", "position_aad_m", ("x", "y", "z"))
    pos["true_position"] = {"qft": true["qft"], "arducopter": true["arducopter"], "per_axis": true["per_axis"],
                            "definition": "mean over x, y, z of mean |true position - reference| (m)"}
    pos["norm"] = {"qft": q.get("pos_aad_norm_m"), "arducopter": a.get("pos_aad_norm_m"),
                   "definition": "mean Euclidean |pos - ref| (true position)"}
    if est:
        pos["navigation_floor"] = {"qft": _mean(q.get("nav_err_aad_m")), "arducopter": _mean(a.get("nav_err_aad_m")),
                                   "definition": "mean over x, y, z of mean |navigation estimate - true position| "
                                                 "(m): the floor of the true-position AAD of a stack that tracks its "
                                                 "estimate"}
    n = q.get("n_ok")
    pos_def = ("mean over x, y, z of mean |navigation estimate - reference| (m; what a flight log records)" if est
               else "mean over x, y, z of mean |position - reference| (m, true position)")
    return {"attitude_aad_deg": att, "position_aad_m": pos,
            "flights_per_stack": n,
            "definitions": {"attitude_aad_deg": "mean over roll and pitch of mean |angle - attitude setpoint| (deg)",
                            "position_aad_m": pos_def},
            "source": {"ours": "computed in this run: simulate_square stage, QFT-fuzzy (flown design) and "
                               "ArduCopter stacks on the same S-curve reference, [RECON] configuration",
                       "paper": PAPER["source"]}}


def _reduction(qft, ardu):
    if qft is None or ardu is None or ardu <= 0:
        return None
    return 100.0 * (1.0 - qft / ardu)


def disturbance_block(dist: dict | None) -> dict:
    """Hanging mass (gimbal and hover): peak attitude error over the sampled plants and mean
    recovery time, QFT-fuzzy stack (flown design) and ArduCopter."""
    out = {"peak_deg": None, "recovery_s": None, "paper_peak_deg": PAPER["disturbance_peak_deg"],
           "paper_recovery_s": PAPER["disturbance_recovery_s"], "cases": {}}
    for case, stacks in ((dist or {}).get("cases") or {}).items():
        row = {}
        for st, m in stacks.items():
            pk = m.get("att_peak_deg")
            rec = m.get("recovery_time_s") or {}
            row[st] = {"peak_deg": None if pk is None else float(np.max(pk)),
                       "recovery_s": rec.get("mean") if isinstance(rec, dict) else None,
                       "recovery_max_s": rec.get("max") if isinstance(rec, dict) else None,
                       "n_samples": m.get("n_samples"), "recovery_definition": m.get("recovery_definition")}
        out["cases"][case] = row
    g = out["cases"].get("gimbal", {}).get("qft_fuzzy") or next(
        (r.get("qft_fuzzy") for r in out["cases"].values() if r.get("qft_fuzzy")), None)
    if g:
        out["peak_deg"], out["recovery_s"] = g["peak_deg"], g["recovery_s"]
        out["case"] = "gimbal" if "gimbal" in out["cases"] else next(iter(out["cases"]))
    out["definition"] = ("peak_deg: the largest attitude error after the release over the sampled plants "
                         "(deg); recovery_s: the mean over plants of the scenario's recovery time")
    return out


def build_report(run) -> dict:
    """report.json from a finished (or partly finished) :class:`experiments.pipeline.run.Run`."""
    res = run.results
    study = run.study
    pc = paper_comparison(res.get("simulate_square"))
    verify = res.get("verify") or {}
    design = res.get("design") or {}
    tune = res.get("tune") or {}
    cert = res.get("certify")
    red = _reduction(pc["position_aad_m"]["qft"], pc["position_aad_m"]["arducopter"])
    att_red = _reduction(pc["attitude_aad_deg"]["qft"], pc["attitude_aad_deg"]["arducopter"])
    dist = disturbance_block(res.get("simulate_disturbance"))
    report = {
        "title": f"qftjax run: {study.name}",
        "config": {"source": study.source, "sha256": study.sha256, "name": study.name,
                   "reconstructed": bool(study.contains_recon),
                   "note": ("this configuration is a reconstruction ([RECON] values: the paper's equations and "
                            "coefficients were lost); simulation results are not flight data"
                            if study.contains_recon else "no [RECON] values in the config"),
                   "quick": bool(run.request.quick), "overrides": run.overrides},
        "paper_comparison": pc,
        "position_reduction_percent": red,
        "attitude_reduction_percent": att_red,
        "paper_position_reduction_percent": _reduction(PAPER["position_aad_m"]["qft"], PAPER["position_aad_m"]["arducopter"]),
        "disturbance": dist,
        "design": {"passed": verify.get("passed"), "controller": design.get("controller"),
                   "prefilter": design.get("prefilter"), "hf_gain": design.get("hf_gain"),
                   "tuned_by_qft_tuner": design.get("tuned"), "exports": verify.get("exports"),
                   "flown": tune.get("flown", "design") if tune else "design",
                   "flown_controller": tune.get("controller") if tune.get("flown") == "tuned" else design.get("controller"),
                   "joint_tuning_verification_passed": tune.get("verification_passed")},
        "tuning": ({"test": tune.get("test"), "requirements": tune.get("requirements"), "seeds": tune.get("seeds")}
                   if tune else None),
        "certificate": (None if cert is None else
                        {"certified": cert.get("certified"), "n_samples": cert.get("n_samples"),
                         "n_failures": cert.get("n_failures"), "epsilon": cert.get("epsilon"),
                         "beta": cert.get("beta"), "violation_upper_bound": cert.get("violation_upper_bound"),
                         "statement": cert.get("statement"),
                         "failures_per_requirement": cert.get("failures_per_requirement")}),
        "step": _step_block(res.get("simulate_step")),
        "hover": {case: {st: {"pos_aad_m": m.get("pos_aad_m"), "att_aad_deg": m.get("att_aad_deg")}
                         for st, m in stacks.items()}
                  for case, stacks in ((res.get("simulate_hover") or {}).get("cases") or {}).items()},
        "stages": run.summary_status if hasattr(run, "summary_status") else {},
        "provenance": getattr(run, "provenance", None),
    }
    report["failure"] = failure_headline(report["stages"])
    report["headline"] = _headline(report)
    return json_ready(report)


def _step_block(step: dict | None) -> dict:
    out = {}
    for case, stacks in ((step or {}).get("cases") or {}).items():
        out[case] = {st: {"envelope": m.get("envelope"), "att_aad_deg": m.get("att_aad_deg")}
                     for st, m in stacks.items()}
    return out


def _headline(r: dict) -> str:
    pc = r["paper_comparison"]
    f = lambda v, d=2: "n/a" if v is None else f"{v:.{d}f}"  # noqa: E731
    pm_ = pc["position_aad_m"]
    what = "estimate-based position AAD" if pm_.get("measure") == "estimate" else "position AAD"
    parts = [f"{what} QFT-fuzzy {f(pm_['qft'])} m vs ArduCopter {f(pm_['arducopter'])} m (paper 0.66 vs 1.05)",
             f"attitude AAD {f(pc['attitude_aad_deg']['qft'])} vs {f(pc['attitude_aad_deg']['arducopter'])} deg "
             f"(paper 0.51 vs 1.28)",
             f"hanging-mass peak {f(r['disturbance']['peak_deg'], 1)} deg, recovery {f(r['disturbance']['recovery_s'])} s",
             f"verifier {'PASSED' if r['design']['passed'] else 'FAILED' if r['design']['passed'] is not None else 'n/a'}"]
    c = r.get("certificate")
    if c:
        parts.append(("CERTIFIED" if c["certified"] else "not certified")
                     + f" (N = {c['n_samples']}, upper bound {f(c['violation_upper_bound'], 3)})")
    else:
        parts.append(f"certificate {section_status(r['stages'], 'certify')}")
    return "; ".join(parts)
