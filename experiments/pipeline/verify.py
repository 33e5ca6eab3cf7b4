"""The verification stage of ``qftjax run``: the design stage's controller and prefilter through
the classical verifier (dense grid, every plant, continuous and sampled loop), exported when it
passes."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from experiments.pipeline.records import StageResult

if TYPE_CHECKING:
    from experiments.pipeline.run import Run


@dataclass(frozen=True)
class VerifyResult(StageResult):
    """``verify/stage.json``: the verdict, the exported files, the verifier's summary figures."""
    passed: bool = False
    exports: list | None = None
    summary: dict | None = None


def stage_verify(run: Run, tmp: Path) -> VerifyResult:
    from experiments.design_study import verify_into
    G, F = run.design_tfs("design")
    vj = verify_into(run.study.problem, G, F, tmp)
    return VerifyResult(passed=bool(vj["passed"]), exports=vj.get("exports", []), summary=_verify_summary(vj))


def _verify_summary(vj: dict) -> dict:
    keep = ("passed", "n_plants", "n_frequencies", "failures", "stability", "margins", "sampled_loop")
    return {k: vj[k] for k in keep if k in vj}
