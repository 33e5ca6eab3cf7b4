"""``qftjax run``: the whole study on one config, stage by stage, resumable.

Each stage writes its own sub-directory atomically; a re-run skips the stages already completed
for the same config (same SHA-256), so an interrupted run resumes where it stopped.
"""
from __future__ import annotations

import json
from pathlib import Path

from sims.study import load_study

from experiments.output import atomic_output_dir, provenance, write_json

NAME = "run"
HELP = "run the whole study on a config (default: the shipped paper config), resumable by stage"


def add_arguments(p):
    p.add_argument("--config", default="paper", help="TOML file or shipped config name (default: paper)")
    p.add_argument("--out", default="runs/default", help="output directory (default runs/default)")
    p.add_argument("--force", action="store_true", help="recompute every stage")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


SCENARIO_STAGES = ("step", "disturbance", "square", "hover")


def stages():
    """(name, function(cfg, tmp_dir, args, results) -> summary dict) in run order.

    ``design`` verifies (or tunes, when the config has ``[design.tune]``) the attitude design;
    the scenario stages then fly the designed controller and prefilter in the nonlinear
    simulator with both controller stacks (QFT-fuzzy and ArduCopter)."""
    from experiments.design_study import run_design

    def design(study, tmp, args, results):
        d = run_design(study.problem, tmp, progress=not args.no_progress)
        return {"passed": d["passed"], "controller": d["controller"], "prefilter": d["prefilter"],
                "hf_gain": d["controller_hf_gain"]}

    def scenario(name):
        def fly(study, tmp, args, results):
            from experiments.commands.simulate import simulate_into

            summary = simulate_into(_with_design(study, results.get("design")), name, tmp)
            return {"cases": {case: {st: _headline(m) for st, m in out.items() if st != "comparison"}
                              for case, out in summary["cases"].items()}}
        return fly

    return [("design", design)] + [(f"simulate_{n}", scenario(n)) for n in SCENARIO_STAGES]


def _with_design(study, design: dict | None):
    """The study flying the design stage's controller/prefilter (its JSON coefficients)."""
    if not design or not design.get("controller"):
        return study
    from qftjax.linear.tf import TransferFunction
    tf = lambda d: TransferFunction(d["num"], d["den"])  # noqa: E731
    return study.with_design(tf(design["controller"]),
                             tf(design["prefilter"]) if design.get("prefilter") else None)


def _headline(m: dict) -> dict:
    keys = ("n_samples", "n_ok", "att_aad_deg", "pos_aad_norm_m", "att_peak_deg", "recovery_time_s")
    return {k: m[k] for k in keys if k in m}


def _done(stage_dir: Path, sha: str) -> dict | None:
    marker = stage_dir / "stage.json"
    if not marker.is_file():
        return None
    data = json.loads(marker.read_text())
    return data if data.get("config_sha256") == sha else None


def run(args) -> int:
    cfg = load_study(args.config)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"config": cfg.source, "config_sha256": cfg.sha256, "stages": {}, "provenance": provenance(cfg)}
    ok = True
    for name, fn in stages():
        stage_dir = out / name
        prev = None if args.force else _done(stage_dir, cfg.sha256)
        if prev is not None:
            print(f"[{name}] already complete for this config: kept ({stage_dir})")
            result = prev["result"]
        else:
            print(f"[{name}] running ...")
            with atomic_output_dir(stage_dir) as tmp:
                result = fn(cfg, tmp, args, summary["stages"])
                write_json(tmp / "stage.json", {"stage": name, "config_sha256": cfg.sha256, "result": result,
                                                "provenance": summary["provenance"]})
        summary["stages"][name] = result
        ok = ok and bool(result.get("passed", True))
        if name == "design" and not result.get("passed", True):
            print("[design] the classical verifier FAILED this design; the scenarios below fly it anyway "
                  "(see design/verification.json)")
    write_json(out / "summary.json", summary)
    print(f"run complete: {'all stages passed' if ok else 'some stage FAILED'}; summary in {out / 'summary.json'}")
    return 0 if ok else 1
