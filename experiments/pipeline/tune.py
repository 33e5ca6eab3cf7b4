"""The joint tuning stage of ``qftjax run``: fuzzy position controllers and the QFT attitude
design tuned together through the simulator (:mod:`optimize.joint`), from the verified design;
the tuned design is flown only if the classical verifier passes it."""
from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from experiments.pipeline.records import StageResult

if TYPE_CHECKING:
    from experiments.pipeline.run import Run


@dataclass(frozen=True)
class TuneResult(StageResult):
    """``tune/stage.json``: whether the verifier passed the tuned design, which design the later
    stages fly ("tuned" or "design"), the tuned controller/prefilter ({num, den}), the held-out
    test headline per stack, the requirements' verdicts, the seeds used, the wall time."""
    verification_passed: bool = False
    flown: str = "design"
    controller: dict | None = None
    prefilter: dict | None = None
    test: dict | None = None
    requirements: dict | None = None
    seeds: dict | None = None
    wall_time_s: float | None = None


def stage_tune(run: Run, tmp: Path) -> TuneResult:
    """Joint tuning from the verified design; the tuned config is flown only if the verifier
    passes it (a tuned result it rejects is not a result)."""
    from dataclasses import replace

    from experiments.pipeline.verify import VerifyResult
    from optimize.joint import tune_study
    from optimize.joint.config import tuning_config
    G, F = run.design_tfs("design")
    start = run.study.with_design(G, F) if G is not None else run.study
    tcfg = tuning_config(run.study)
    verified = run.result("verify", VerifyResult)
    if verified is not None and verified.passed and tcfg.qft_start == "auto":
        tcfg = replace(tcfg, qft_start="config")     # start from the verified design stage's design
    work = run.work("tune")
    resume = (work / "checkpoint.pkl").is_file()
    if resume:
        print(f"[tune] resuming from {work / 'checkpoint.pkl'}")
    res = tune_study(start, work, progress=run.progress, resume=resume, tuning=tcfg)
    for f in work.iterdir():
        if f.is_file() and f.name != "checkpoint.pkl":
            shutil.copy2(f, tmp / f.name)
    passed = bool(res["verification"]["passed"])
    C, Fp = _tuned_design(tmp / "tuned.toml")
    if C is not None and G is not None:
        _nichols_before_after(run.study.problem, G, C, tmp)
    return TuneResult(verification_passed=passed, flown="tuned" if passed else "design",
                      controller=C, prefilter=Fp,
                      test={k: _headline(v) for k, v in res["test"].items() if isinstance(v, dict)},
                      requirements=res["requirements"], seeds=res["seeds"], wall_time_s=res["wall_time_s"])


def _headline(h: dict) -> dict:
    return {k: v for k, v in h.items() if k != "cases"}


def _tuned_design(path: Path):
    from experiments.design_study import tf_json
    from sims.study import load_study
    p = load_study(str(path)).problem
    return tf_json(p.controller), tf_json(p.prefilter)


def _nichols_before_after(cfg, G_before, C_after: dict, out: Path) -> None:
    """Nichols chart of the nominal loop of problem ``cfg`` before and after joint tuning over
    the design's bounds."""
    import numpy as np

    from qftjax import nichols
    from qftjax.bounds import compute_bounds, phase_grid
    from qftjax.linear.freqresp import freqresp_np
    from qftjax.linear.tf import TransferFunction
    from qftjax.templates import compute_template
    from qftjax.verify import plant_coeffs_np
    samples = cfg.template_samples()
    template = compute_template(cfg.plant, samples, cfg.frequencies_rad_s)
    bounds = compute_bounds(template, list(cfg.specs), phase_grid(cfg.phase_step_deg))
    w = np.logspace(np.log10(cfg.frequencies_rad_s.min()) - 1, np.log10(cfg.frequencies_rad_s.max()) + 1, 600)
    P0w = freqresp_np(plant_coeffs_np(cfg.plant, samples), w)[0]
    G_after = TransferFunction(C_after["num"], C_after["den"])
    loops = {"L0 before joint tuning (design stage)": (w, freqresp_np(G_before, w) * P0w),
             "L0 after joint tuning": (w, freqresp_np(G_after, w) * P0w)}
    fig = nichols.nichols_chart(bounds, None, loops, f"{cfg.name}: nominal loop before / after joint tuning",
                                recon=cfg.contains_recon)
    nichols.save(fig, out / "nichols_before_after", False)
