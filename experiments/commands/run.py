"""``qftjax run``: the whole study on one config, stage by stage, resumable.

Stages: design → verify → tune (joint, through the simulator) → simulate the paper's four
experiments → certify → report. Each stage writes its own sub-directory atomically; a re-run
skips the stages already completed with the same inputs (config SHA-256 and the results of the
stages before), so an interrupted run resumes where it stopped; the tuning and the certificate
also resume inside their stage (checkpoint and sample chunks under ``OUT/.work``). A stage that
fails keeps everything finished before it, records which stage failed and why, and the report
is still written from what exists.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import time
import traceback
from pathlib import Path

from qftjax.errors import QFTInputError

from experiments.output import atomic_output_dir, is_storage_error, provenance, write_json
from experiments.report.failures import failure_headline, fix_hint

NAME = "run"
HELP = ("run the whole study on a config (default: the shipped paper config): design, verify, tune, "
        "simulate, certify, report; resumable by stage")

SCENARIO_STAGES = ("step", "disturbance", "square", "hover")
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


def add_arguments(p):
    p.add_argument("--config", default="paper", help="TOML file or shipped config name (default: paper)")
    p.add_argument("--out", default="runs/default", help="output directory (default runs/default)")
    p.add_argument("--quick", action="store_true",
                   help="small sample counts: the whole study in a few minutes (a smoke run, not a result)")
    p.add_argument("--seed", type=int, default=None,
                   help="base seed: design/verification N, scenarios N, tuning N+1000/2000/3000, certify N+4000")
    p.add_argument("--force", action="store_true", help="recompute every stage")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="persistent JAX compilation cache (opt-in; also $QFTJAX_COMPILE_CACHE)")


# ----------------------------------------------------------------------------------------- stages
class Run:
    """What the stages share: the effective study, its raw TOML, the output root, the options and
    the results of the stages so far."""

    def __init__(self, study, raw, overrides, out: Path, args):
        self.study, self.raw, self.overrides, self.out, self.args = study, raw, overrides, out, args
        self.results: dict = {}
        self.key = ""              # the running stage's key (its resumable work lives under .work/<stage>-<key>)
        self.progress = not args.no_progress
        from experiments.run_config import is_flight_study
        self.flight = is_flight_study(raw)

    def work(self, stage: str) -> Path:
        """Persistent work directory of the running stage (checkpoints, sample chunks), keyed by
        the stage's inputs so a changed config never resumes a stale one."""
        return self.out / ".work" / f"{stage}-{self.key[:16]}"

    def design_tfs(self, which: str = "flown"):
        """(controller, prefilter) TransferFunctions: "design" (the design stage's) or "flown"
        (after joint tuning when it verified, else the design stage's)."""
        from qftjax.linear.tf import TransferFunction
        tf = lambda d: None if not d else TransferFunction(d["num"], d["den"])  # noqa: E731
        src = self.results.get("design") or {}
        if which == "flown":
            t = self.results.get("tune") or {}
            if t.get("flown") == "tuned" and t.get("controller"):
                src = t
        return tf(src.get("controller")), tf(src.get("prefilter"))

    def flown_study(self):
        """The study flown by the scenario and certificate stages: the joint-tuned config (fuzzy
        and QFT) when the tuning verified, else the config flying the design stage's design."""
        t = self.results.get("tune") or {}
        if t.get("flown") == "tuned":
            from sims.study import load_study
            return load_study(str(self.out / "tune" / "tuned.toml"))
        G, F = self.design_tfs("design")
        return self.study if G is None else self.study.with_design(G, F)


def stage_design(run: Run, tmp: Path) -> dict:
    from experiments.design_study import run_design
    d = run_design(run.study.problem, tmp, progress=run.progress, verify_design=False,
                   checkpoint=run.work("design") / "tuner.pkl")
    return {"controller": d["controller"], "prefilter": d["prefilter"], "hf_gain": d["controller_hf_gain"],
            "tuned": d["tuning"] is not None, "infeasible_frequencies": d["infeasible_frequencies"],
            "tuning_status": (d["tuning"] or {}).get("status"), "plots": d["plots"]}


def stage_verify(run: Run, tmp: Path) -> dict:
    from experiments.design_study import verify_into
    G, F = run.design_tfs("design")
    vj = verify_into(run.study.problem, G, F, tmp)
    return {"passed": bool(vj["passed"]), "exports": vj.get("exports", []), "summary": _verify_summary(vj)}


def _verify_summary(vj: dict) -> dict:
    keep = ("passed", "n_plants", "n_frequencies", "failures", "stability", "margins", "sampled_loop")
    return {k: vj[k] for k in keep if k in vj}


def stage_tune(run: Run, tmp: Path) -> dict:
    """Joint tuning from the verified design; the tuned config is flown only if the verifier
    passes it (a tuned result it rejects is not a result)."""
    from dataclasses import replace

    from optimize.joint import tune_study
    from optimize.joint.config import tuning_config
    G, F = run.design_tfs("design")
    start = run.study.with_design(G, F) if G is not None else run.study
    tcfg = tuning_config(run.study)
    if run.results.get("verify", {}).get("passed") and tcfg.qft_start == "auto":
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
        _nichols_before_after(run, G, C, tmp)
    return {"verification_passed": passed, "flown": "tuned" if passed else "design",
            "controller": C, "prefilter": Fp, "test": {k: _headline(v) for k, v in res["test"].items()
                                                       if isinstance(v, dict)},
            "requirements": res["requirements"], "seeds": res["seeds"], "wall_time_s": res["wall_time_s"]}


def _headline(h: dict) -> dict:
    return {k: v for k, v in h.items() if k != "cases"}


def _tuned_design(path: Path):
    from sims.study import load_study
    from experiments.design_study import tf_json
    p = load_study(str(path)).problem
    return tf_json(p.controller), tf_json(p.prefilter)


def _nichols_before_after(run: Run, G_before, C_after: dict, out: Path) -> None:
    """Nichols chart of the nominal loop before and after joint tuning over the design's bounds."""
    import numpy as np

    from qftjax import nichols
    from qftjax.bounds import compute_bounds, phase_grid
    from qftjax.linear.tf import TransferFunction
    from qftjax.templates import compute_template
    from qftjax.linear.freqresp import freqresp_np
    from qftjax.verify import plant_coeffs_np
    cfg = run.study.problem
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


def stage_simulate(name: str):
    def fly(run: Run, tmp: Path) -> dict:
        from experiments.commands.simulate import simulate_into
        summary = simulate_into(run.flown_study(), name, tmp)
        return {"flown": (run.results.get("tune") or {}).get("flown", "design"),
                "cases": {case: {st: _scenario_headline(m) for st, m in out.items() if st != "comparison"}
                          for case, out in summary["cases"].items()},
                "monte_carlo": summary.get("monte_carlo")}
    return fly


def _scenario_headline(m: dict) -> dict:
    keys = ("n_samples", "n_ok", "att_aad_deg", "pos_aad_m", "pos_aad_norm_m", "pos_aad_est_m", "att_peak_deg",
            "tilt_peak_deg", "recovery_time_s", "recovery_definition", "sat_fraction", "envelope")
    return {k: m[k] for k in keys if k in m}


def stage_certify(run: Run, tmp: Path) -> dict:
    import argparse

    from experiments.commands.certify import _certify
    from sims.montecarlo.certify import certify_seeds, check_fresh_seed
    study = run.flown_study()
    cfg = study.certify
    used = certify_seeds(study)
    for k, v in ((run.results.get("tune") or {}).get("seeds") or {}).items():
        used[f"tuning.seeds.{k}"] = v
    check_fresh_seed(cfg.seed, used)
    work = run.work("certify")
    args = argparse.Namespace(no_progress=not run.progress, no_worst_case=False)
    _certify(study, cfg, used, work, args, time.time(), "flown design of this run")
    cert = json.loads((work / "certificate.json").read_text())
    shutil.copytree(work / "report", tmp, dirs_exist_ok=True)
    return {k: cert.get(k) for k in ("certified", "n_samples", "n_failures", "epsilon", "beta",
                                     "violation_upper_bound", "statement", "failures_per_requirement",
                                     "worst_case_search", "design_hash")}


def stage_report(run: Run, tmp: Path) -> dict:
    from experiments.report import build_report, write_html
    rep = build_report(run)
    write_json(tmp / "report.json", rep)
    write_html(rep, run.out, tmp / "report.html")
    return {"files": ["report.json", "report.html"], "headline": rep.get("headline")}


def stages():
    """(name, function(run, tmp_dir) -> result dict, needs-a-flight-study) in run order."""
    return ([("design", stage_design, False), ("verify", stage_verify, False), ("tune", stage_tune, True)]
            + [(f"simulate_{n}", stage_simulate(n), True) for n in SCENARIO_STAGES]
            + [("certify", stage_certify, True), ("report", stage_report, False)])


# ------------------------------------------------------------------------------------- the driver
def _key(sha: str, name: str, before: dict) -> str:
    blob = json.dumps({"config": sha, "stage": name, "before": before}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _done(stage_dir: Path, key: str) -> dict | None:
    marker = stage_dir / "stage.json"
    if not marker.is_file():
        return None
    data = json.loads(marker.read_text())
    return data if data.get("stage_key") == key and data.get("status") == "completed" else None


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


def run(args) -> int:
    from optimize.compile_cache import enable
    from experiments.run_config import is_flight_study, load_run_config, quick_compiler_flags
    xla_flags = quick_compiler_flags() if args.quick else []   # before the first JAX computation
    enable(args.compile_cache)
    study, raw, overrides = load_run_config(args.config, args.quick, args.seed)   # every check first
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise QFTInputError("--out", str(out), "a directory (this path is a file)")
    if is_flight_study(raw):
        _check_certificate_seed(study)
    R = Run(study, raw, overrides, out, args)
    summary = R.summary = {"config": study.source, "config_sha256": study.sha256, "quick": bool(args.quick),
               "seed": args.seed, "overrides": overrides, "stages": {}, "stage_status": {},
               "provenance": provenance(study), "xla_flags_added": xla_flags}
    R.summary_status, R.provenance = summary["stage_status"], summary["provenance"]
    plan = stages()
    todo = [n for n, _, flight in plan if R.flight or not flight]
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(study.text)
    secs, basis = _expected(out, bool(args.quick), todo)
    print(f"qftjax run: {study.name} ({'quick' if args.quick else 'full'}), {len(todo)} stages, expected about "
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
        prev = None if args.force else _done(stage_dir, key)
        if prev is not None:
            print(f"{head} already complete: kept ({stage_dir})")
            summary["stages"][name] = R.results[name] = prev["result"]
            summary["stage_status"][name] = {"status": "completed", "wall_time_s": prev.get("wall_time_s"),
                                             "reused": True}
            continue
        print(f"{head} running ...", flush=True)
        R.key = key
        t0 = time.time()
        try:
            with atomic_output_dir(stage_dir) as tmp:
                result = fn(R, tmp)
                wall = time.time() - t0
                write_json(tmp / "stage.json", {"stage": name, "status": "completed", "stage_key": key,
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
        # the result as stored (JSON types: numpy scalars as numbers, inf/NaN as null), so the next
        # stage's key is the same in this run and in a re-run that reads it back
        result = json.loads((stage_dir / "stage.json").read_text())["result"]
        summary["stages"][name] = result
        R.results[name] = result
        summary["stage_status"][name] = {"status": "completed", "wall_time_s": wall}
        print(f"{head} done in {wall:.0f} s{_verdict(name, result)}")
    R.results = summary["stages"]
    ok = failed is None and all(_passed(n, r) for n, r in summary["stages"].items())
    summary["failed_stage"] = failed
    summary["passed"] = ok
    write_json(out / "summary.json", summary)
    rep = out / "report" / "report.html"
    verdict = ("all stages passed" if ok else failure_headline(summary["stage_status"]) if failed
               else "a check FAILED")
    print(f"run complete: {verdict}; summary {out / 'summary.json'}" + (f", report {rep}" if rep.is_file() else ""))
    return 0 if ok else 1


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
