"""A failed stage of ``qftjax run`` as its headline: which stage, why, and how to fix it; and what
each report section says when the stage it depends on did not complete."""
from __future__ import annotations

from qftjax.errors import NumericalError, QFTInputError
from qftjax.optional import MissingPackageError

RERUN = "then run the same `qftjax run` again: completed stages are kept"


def fix_hint(exc: BaseException, stage: str) -> str:
    """One sentence: what to change so ``stage`` passes."""
    if isinstance(exc, MissingPackageError):
        return f"install the missing package: {exc.install}; {RERUN}"
    if isinstance(exc, QFTInputError):
        return f"correct {exc.field} ({exc.allowed}); {RERUN}"
    if isinstance(exc, NumericalError):
        return (f"a non-finite value in {exc.stage} (sample {exc.sample}): check the config's ranges and "
                f"gains for that stage; {RERUN}")
    if isinstance(exc, MemoryError):
        return f"not enough memory: lower the stage's sample counts or chunk_size in the config; {RERUN}"
    if isinstance(exc, OSError):
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        return f"a file-system error{where}: free space or fix permissions of --out; {RERUN}"
    return (f"an internal error: the traceback is in summary.json (stage_status.{stage}.traceback); "
            f"report it with that traceback; {RERUN}")


def failure_headline(stages: dict) -> str | None:
    """'Stage X FAILED: error. Fix: ...' for the first failed stage (None when none failed)."""
    for name, s in (stages or {}).items():
        if isinstance(s, dict) and s.get("status") == "failed":
            fix = s.get("fix") or RERUN
            return f"Stage {name} FAILED: {s.get('error') or 'no error recorded'}. Fix: {fix}."
    return None


def section_status(stages: dict, stage: str) -> str:
    """What a report section fed by ``stage`` shows when it has no result: 'failed: why',
    'skipped: why', or 'not run'."""
    s = (stages or {}).get(stage)
    if not isinstance(s, dict):
        return "not run"
    if s.get("status") == "failed":
        return f"failed (stage {stage}): {s.get('error') or 'no error recorded'}"
    if s.get("status") == "skipped":
        return f"skipped (stage {stage}): {s.get('note') or ''}".rstrip(": ")
    return "not run"
