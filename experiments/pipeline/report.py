"""The report stage of ``qftjax run``: ``report.json`` (every number from the stages' results) and
a self-contained ``report.html``, written from whatever stages finished (see
:mod:`experiments.report`)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from experiments.output import write_json
from experiments.pipeline.records import StageResult

if TYPE_CHECKING:
    from experiments.pipeline.run import Run


@dataclass(frozen=True)
class ReportResult(StageResult):
    """``report/stage.json``: the files written and the report's headline."""
    files: list | None = None
    headline: str | None = None


def stage_report(run: Run, tmp: Path) -> ReportResult:
    from experiments.report import build_report, write_html
    rep = build_report(run)
    write_json(tmp / "report.json", rep)
    write_html(rep, run.out, tmp / "report.html")
    return ReportResult(files=["report.json", "report.html"], headline=rep.get("headline"))
