"""``qftjax run``: the whole study on one config, stage by stage, resumable.

Each stage writes its own sub-directory atomically; a re-run skips the stages already completed
for the same config (same SHA-256), so an interrupted run resumes where it stopped.
"""
from __future__ import annotations

import json
from pathlib import Path

from qftjax.config import load_config

from experiments.output import atomic_output_dir, write_json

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

    def design(cfg, tmp, args, results):
        d = run_design(cfg, tmp, progress=not args.no_progress)
        return {"passed": d["passed"], "controller": d["controller"], "prefilter": d["prefilter"],
                "hf_gain": d["controller_hf_gain"]}

    def scenario(name):
        def fly(cfg, tmp, args, results):
            from experiments.commands.simulate import simulate_into

            raw = _with_design(cfg.raw, results.get("design"))
            summary = simulate_into(cfg, name, tmp, raw=raw)
            return {"cases": {case: {st: _headline(m) for st, m in out.items() if st != "comparison"}
                              for case, out in summary["cases"].items()}}
        return fly

    return [("design", design)] + [(f"simulate_{n}", scenario(n)) for n in SCENARIO_STAGES]


def _with_design(raw: dict, design: dict | None) -> dict:
    """The config tables with ``[design]`` replaced by the design stage's controller/prefilter."""
    if not design or not design.get("controller"):
        return raw
    new = dict(raw)
    d = dict(raw.get("design", {}))
    d["controller"] = {k: design["controller"][k] for k in ("num", "den")}
    if design.get("prefilter"):
        d["prefilter"] = {k: design["prefilter"][k] for k in ("num", "den")}
    new["design"] = d
    return new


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
    cfg = load_config(args.config)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"config": cfg.source, "config_sha256": cfg.sha256, "stages": {}}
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
                write_json(tmp / "stage.json", {"stage": name, "config_sha256": cfg.sha256, "result": result})
        summary["stages"][name] = result
        ok = ok and bool(result.get("passed", True))
        if name == "design" and not result.get("passed", True):
            print("[design] the classical verifier FAILED this design; the scenarios below fly it anyway "
                  "(see design/verification.json)")
    write_json(out / "summary.json", summary)
    print(f"run complete: {'all stages passed' if ok else 'some stage FAILED'}; summary in {out / 'summary.json'}")
    return 0 if ok else 1
