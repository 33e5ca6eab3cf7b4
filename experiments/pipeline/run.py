"""The whole study on one config, stage by stage, resumable (``qftjax run``).

Stages: design → verify → tune (joint, through the simulator) → simulate the paper's four
experiments → certify → report. Each stage writes its own sub-directory atomically; a re-run
skips the stages already completed with the same inputs (config SHA-256 and the results of the
stages before), so an interrupted run resumes where it stopped; the tuning and the certificate
also resume inside their stage (checkpoint and sample chunks under ``OUT/.work``). A stage that
fails keeps everything finished before it, records which stage failed and why, and the report
is still written from what exists.

A stage is a function ``(run: Run, tmp: Path) -> StageResult`` (a plain JSON dict is accepted
too); its result is stored in ``<stage>/stage.json`` and, on resume, read back from there:
:attr:`Run.results` holds the stored JSON objects, :meth:`Run.result` a stage's typed result.
"""
from __future__ import annotations

import hashlib
import json
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

from experiments.output import (
    atomic_output_dir,
    is_storage_error,
    provenance,
    write_json,
)
from experiments.pipeline.certify import stage_certify
from experiments.pipeline.design import DesignStageResult, stage_design
from experiments.pipeline.report import stage_report
from experiments.pipeline.scenarios import SCENARIO_STAGES, stage_simulate
from experiments.pipeline.tune import TuneResult, stage_tune
from experiments.pipeline.verify import stage_verify
from experiments.report.failures import failure_headline, fix_hint
from qftjax.errors import QFTInputError
from qftjax.testhooks import kill_point

STAGES = ("design", "verify", "tune", *(f"simulate_{n}" for n in SCENARIO_STAGES), "certify", "report")
# Rough wall time per stage (s) on a 2-core CPU, measured with `qftjax run` on the shipped paper
# config (full) and with --quick (cold, otherwise idle machine), 2026-12; only used to announce the
# expected duration up front when OUT holds no earlier run (then that run's own stage times are used).
ROUGH_STAGE_S = {False: {"design": 150, "verify": 40, "tune": 600, "simulate_step": 60,
                         "simulate_disturbance": 60, "simulate_square": 120, "simulate_hover": 45,
                         "certify": 300, "report": 20},
                 True: {"design": 25, "verify": 1, "tune": 125, "simulate_step": 19,
                        "simulate_disturbance": 25, "simulate_square": 5, "simulate_hover": 3,
                        "certify": 25, "report": 1}}


@dataclass(frozen=True)
class RunRequest:
    """The whole study on ``config`` into ``out``."""
    config: str = "paper"
    out: str = "runs/default"
    quick: bool = False               # small sample counts (a smoke run, not a result)
    seed: int | None = None           # base seed (None: the config's)
    force: bool = False               # recompute every stage
    progress: bool = True
    compile_cache: str | None = None  # persistent JAX compilation cache (None: $QFTJAX_COMPILE_CACHE)


@dataclass(frozen=True)
class RunOutcome:
    passed: bool                      # every stage completed and every check passed
    failed_stage: str | None
    verdict: str                      # one line: all passed / the failed stage, why and the fix / a check failed
    summary: Path                     # OUT/summary.json
    report: Path | None               # OUT/report/report.html, when written

    @property
    def exit_code(self) -> int:
        return 0 if self.passed else 1


# ----------------------------------------------------------------------------------------- stages
class Run:
    """What the stages share: the effective study, its raw TOML, the output root, the request and
    the results of the stages so far (as stored: JSON objects), the summary being written."""

    def __init__(self, study, raw, overrides, out: Path, request: RunRequest):
        self.study, self.raw, self.overrides, self.out, self.request = study, raw, overrides, out, request
        self.results: dict = {}
        self.key = ""              # the running stage's key (its resumable work lives under .work/<stage>-<key>)
        self.progress = request.progress
        from experiments.run_config import is_flight_study
        self.flight = is_flight_study(raw)
        self.summary: dict = {}
        self.summary_status: dict = {}
        self.provenance: dict | None = None

    def result(self, stage: str, cls):
        """Stage ``stage``'s result as ``cls`` (a :class:`StageResult`), None if it has none."""
        d = self.results.get(stage)
        return None if d is None else cls.from_json(d)

    def work(self, stage: str) -> Path:
        """Persistent work directory of the running stage (checkpoints, sample chunks), keyed by
        the stage's inputs so a changed config never resumes a stale one."""
        return self.out / ".work" / f"{stage}-{self.key[:16]}"

    def design_tfs(self, which: str = "flown"):
        """(controller, prefilter) TransferFunctions: "design" (the design stage's) or "flown"
        (after joint tuning when it verified, else the design stage's)."""
        from qftjax.linear.tf import TransferFunction
        tf = lambda d: None if not d else TransferFunction(d["num"], d["den"])
        src = self.result("design", DesignStageResult) or DesignStageResult()
        if which == "flown":
            t = self.result("tune", TuneResult)
            if t is not None and t.flown == "tuned" and t.controller:
                return tf(t.controller), tf(t.prefilter)
        return tf(src.controller), tf(src.prefilter)

    def flown_study(self):
        """The study flown by the scenario and certificate stages: the joint-tuned config (fuzzy
        and QFT) when the tuning verified, else the config flying the design stage's design."""
        t = self.result("tune", TuneResult)
        if t is not None and t.flown == "tuned":
            from sims.study import load_study
            return load_study(str(self.out / "tune" / "tuned.toml"))
        G, F = self.design_tfs("design")
        return self.study if G is None else self.study.with_design(G, F)


def stages():
    """(name, function(run, tmp_dir) -> result, needs-a-flight-study) in run order."""
    return ([("design", stage_design, False), ("verify", stage_verify, False), ("tune", stage_tune, True)]
            + [(f"simulate_{n}", stage_simulate(n), True) for n in SCENARIO_STAGES]
            + [("certify", stage_certify, True), ("report", stage_report, False)])


# ------------------------------------------------------------------------------------- the driver
def _key(sha: str, name: str, before: dict) -> str:
    blob = json.dumps({"config": sha, "stage": name, "before": before}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _done(stage_dir: Path, key: str) -> dict | None:
    """The stored result of the stage if it completed with these inputs; None otherwise, and when
    ``stage.json`` fails its check (against its header ``stage.json.meta``, :mod:`qftjax.integrity`):
    then it is reported and moved aside, and the stage runs again; it is never read."""
    from qftjax import integrity
    payload = integrity.load_valid(stage_dir / "stage.json", kind="stage", config_hash=None, sidecar=True,
                                   what="stage result", action="running the stage again")
    if payload is None:
        return None
    data = json.loads(payload)
    return data if data.get("stage_key") == key and data.get("status") == "completed" else None


def _write_stage(path: Path, key: str, data: dict) -> None:
    """``stage.json`` (indented JSON, as :func:`write_json` writes it) with its header
    ``stage.json.meta`` (checksum, version, the stage key): a checked record."""
    from experiments.output import json_ready
    from qftjax import integrity
    integrity.write_record(path, (json.dumps(json_ready(data), indent=2) + "\n").encode(), kind="stage",
                           config_hash=key[:16], sidecar=True)


def _expected(out: Path, quick: bool, todo: list[str]) -> tuple[float, str]:
    prev = out / "summary.json"
    if prev.is_file():
        try:
            times = {k: v.get("wall_time_s") for k, v in json.loads(prev.read_text())["stage_status"].items()}
            if all(isinstance(times.get(s), (int, float)) for s in todo):
                return sum(times[s] for s in todo), "this directory's previous run"
        except (json.JSONDecodeError, KeyError, AttributeError):
            pass
    return sum(ROUGH_STAGE_S[quick].get(s, 0) for s in todo), "rough 2-core CPU figures"


def run_study(req: RunRequest) -> RunOutcome:
    """Every input checked, then each stage in turn (kept when complete with the same inputs);
    writes ``OUT/summary.json`` and prints a line per stage."""
    from experiments.run_config import (
        is_flight_study,
        load_run_config,
        quick_compiler_flags,
    )
    from optimize.compile_cache import CompileLog, enable
    xla_flags = quick_compiler_flags() if req.quick else []   # before the first JAX computation
    cache_dir = enable(req.compile_cache)
    compiles = CompileLog()
    study, raw, overrides = load_run_config(req.config, req.quick, req.seed)   # every check first
    out = Path(req.out)
    if out.exists() and not out.is_dir():
        raise QFTInputError("--out", str(out), "a directory (this path is a file)")
    if is_flight_study(raw):
        _check_certificate_seed(study)
    R = Run(study, raw, overrides, out, req)
    summary = R.summary = {"config": study.source, "config_sha256": study.sha256, "quick": bool(req.quick),
               "seed": req.seed, "overrides": overrides, "stages": {}, "stage_status": {},
               "provenance": provenance(study), "xla_flags_added": xla_flags,
               "compile_cache": cache_dir}
    R.summary_status, R.provenance = summary["stage_status"], summary["provenance"]
    plan = stages()
    todo = [n for n, _, flight in plan if R.flight or not flight]
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(study.text)
    secs, basis = _expected(out, bool(req.quick), todo)
    print(f"qftjax run: {study.name} ({'quick' if req.quick else 'full'}), {len(todo)} stages, expected about "
          f"{secs / 60:.0f} min ({basis}; stages already complete are skipped)")
    failed = None
    for i, (name, fn, flight) in enumerate(plan, 1):
        head = f"[{i}/{len(plan)} {name}]"
        stage_dir = out / name
        if flight and not R.flight:
            summary["stage_status"][name] = {"status": "skipped", "note": "the config is a SISO QFT problem "
                                             "([plant]), not the quadrotor: no flight stages"}
            print(f"{head} skipped: not a quadrotor study")
            continue
        if failed is not None and name != "report":
            summary["stage_status"][name] = {"status": "skipped", "note": f"stage {failed} failed"}
            print(f"{head} skipped: stage {failed} failed")
            continue
        key = _key(study.sha256, name, summary["stages"])
        prev = None if req.force else _done(stage_dir, key)
        if prev is not None:
            print(f"{head} already complete: kept ({stage_dir})")
            summary["stages"][name] = R.results[name] = prev["result"]
            summary["stage_status"][name] = {"status": "completed", "wall_time_s": prev.get("wall_time_s"),
                                             "reused": True}
            continue
        print(f"{head} running ...", flush=True)
        kill_point("stage-start", name)     # test hook (qftjax.testhooks): nothing unless set
        R.key = key
        t0 = time.time()
        stage_compiles = CompileLog()
        try:
            with atomic_output_dir(stage_dir) as tmp:
                result = fn(R, tmp)
                if hasattr(result, "to_json"):
                    result = result.to_json()
                wall = time.time() - t0
                _write_stage(tmp / "stage.json", key, {"stage": name, "status": "completed", "stage_key": key,
                                                       "config_sha256": study.sha256, "result": result,
                                                       "wall_time_s": wall, "provenance": summary["provenance"]})
        except KeyboardInterrupt:
            write_json(out / "summary.json", {**summary, "interrupted_in": name})
            raise
        except Exception as exc:          # a stage failure is reported, the finished stages kept
            if is_storage_error(exc):     # the disk, not the stage: every later write fails too
                raise
            failed = name
            summary["stage_status"][name] = {"status": "failed", "error": f"{type(exc).__name__}: {exc}",
                                             "fix": fix_hint(exc, name),
                                             "traceback": traceback.format_exc(limit=8),
                                             "wall_time_s": time.time() - t0}
            print(f"{head} FAILED: {type(exc).__name__}: {exc}")
            continue
        kill_point("stage-done", name)
        # the result as stored (JSON types: numpy scalars as numbers, inf/NaN as null), so the next
        # stage's key is the same in this run and in a re-run that reads it back
        result = json.loads((stage_dir / "stage.json").read_text())["result"]
        summary["stages"][name] = result
        R.results[name] = result
        summary["stage_status"][name] = {"status": "completed", "wall_time_s": wall,
                                         "xla_compilations": stage_compiles.counts()}
        print(f"{head} done in {wall:.0f} s{_verdict(name, result)}")
    R.results = summary["stages"]
    ok = failed is None and all(_passed(n, r) for n, r in summary["stages"].items())
    summary["failed_stage"] = failed
    summary["passed"] = ok
    summary["xla_compilations"] = compiles.counts()   # this process (stages reused from disk compile nothing)
    write_json(out / "summary.json", summary)
    rep = out / "report" / "report.html"
    verdict = ("all stages passed" if ok else failure_headline(summary["stage_status"]) if failed
               else "a check FAILED")
    return RunOutcome(passed=ok, failed_stage=failed, verdict=verdict, summary=out / "summary.json",
                      report=rep if rep.is_file() else None)


def _check_certificate_seed(study) -> None:
    """The certificate's seed must differ from every design, scenario and tuning seed: checked
    before any stage runs (the certify stage checks again with the seeds the tuning recorded)."""
    from optimize.joint.config import tuning_config
    from sims.montecarlo.certify import certify_seeds, check_fresh_seed
    used = certify_seeds(study)
    used.update({f"tuning.seeds.{k}": v for k, v in tuning_config(study).seeds.items()})
    try:
        check_fresh_seed(study.certify.seed, used)
    except QFTInputError as exc:
        raise exc.in_file(study.source) from None


def _passed(name: str, r: dict) -> bool:
    if name == "verify":
        return bool(r.get("passed"))
    if name == "tune":
        return bool(r.get("verification_passed"))
    return True


def _verdict(name: str, r: dict) -> str:
    if name == "verify":
        return ": verifier " + ("PASSED" if r["passed"] else "FAILED")
    if name == "tune":
        return ": tuned design " + ("verified, flown" if r["verification_passed"] else
                                    "REJECTED by the verifier; the design stage's design is flown")
    if name == "certify":
        return ": " + ("CERTIFIED" if r.get("certified") else "not certified")
    return ""
