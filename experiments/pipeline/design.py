"""The QFT design stage: templates, bounds, (tuning), classical verification, plots.

:func:`design` is ``qftjax design`` (one config into one output directory, resumable from the
tuner's checkpoint); :func:`stage_design` is the design stage of ``qftjax run`` (verification is
the next stage's).
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from experiments.output import atomic_output_dir
from experiments.pipeline.records import StageResult

if TYPE_CHECKING:
    from experiments.pipeline.run import Run


@dataclass(frozen=True)
class DesignRequest:
    """A QFT design of one config into ``out`` (replaced only when the design succeeds)."""
    out: str
    config: str = "paper"
    svg: bool = False                 # also SVG plots
    resume: bool = False              # continue from the tuner's checkpoint next to ``out``
    progress: bool = True
    compile_cache: str | None = None  # persistent JAX compilation cache (None: $QFTJAX_COMPILE_CACHE)


@dataclass(frozen=True)
class DesignOutcome:
    name: str           # the problem's name
    passed: bool        # the classical verifier's verdict
    out: str

    @property
    def exit_code(self) -> int:
        return 0 if self.passed else 1


def design(req: DesignRequest) -> DesignOutcome:
    """Design (and verify) ``req.config`` into ``req.out``; the tuner's checkpoint lives beside
    it (``.<out>.design-checkpoint``) until the design completes."""
    from optimize.compile_cache import enable
    enable(req.compile_cache)
    from experiments.design_study import run_design
    from sims.study import load_study

    cfg = load_study(req.config).problem       # the whole file is validated first
    out = Path(req.out)
    ckpt_dir = out.parent / f".{out.name}.design-checkpoint"
    if not req.resume and ckpt_dir.exists():
        shutil.rmtree(ckpt_dir)
    elif req.resume and (ckpt_dir / "tuner.pkl").is_file():
        print(f"resuming the tuning from {ckpt_dir / 'tuner.pkl'}")
    with atomic_output_dir(out) as tmp:
        d = run_design(cfg, tmp, svg=req.svg, progress=req.progress,
                       checkpoint=ckpt_dir / "tuner.pkl" if cfg.tune is not None else None)
    shutil.rmtree(ckpt_dir, ignore_errors=True)
    return DesignOutcome(name=cfg.name, passed=bool(d["passed"]), out=req.out)


@dataclass(frozen=True)
class DesignStageResult(StageResult):
    """The design stage's result (``design/stage.json``): the designed controller and prefilter
    ({num, den} or None), the controller's high-frequency gain, whether the QFT tuner ran and
    how it ended, the frequencies where the bounds are infeasible, the plot files."""
    controller: dict | None = None
    prefilter: dict | None = None
    hf_gain: float | None = None
    tuned: bool = False
    infeasible_frequencies: list | None = None
    tuning_status: str | None = None
    plots: list | None = None


def stage_design(run: Run, tmp: Path) -> DesignStageResult:
    from experiments.design_study import run_design
    d = run_design(run.study.problem, tmp, progress=run.progress, verify_design=False,
                   checkpoint=run.work("design") / "tuner.pkl")
    return DesignStageResult(controller=d["controller"], prefilter=d["prefilter"], hf_gain=d["controller_hf_gain"],
                             tuned=d["tuning"] is not None, infeasible_frequencies=d["infeasible_frequencies"],
                             tuning_status=(d["tuning"] or {}).get("status"), plots=d["plots"])
