"""Re-design for a changed vehicle (``--set KEY=VALUE`` edits or an ArduPilot .param file),
warm-started from a previous run, verified, exported, diffed against the previous design, and
optionally certified (``qftjax retune``; the helpers are :mod:`experiments.retune`).

:func:`retune` checks every input before computing anything (bad input: ``QFTInputError``,
nothing written), then writes ``OUT`` atomically; its outcome is ``retune.json``'s content.
The new design failing the classical verifier is a result, not an error: every output is still
written and ``retune.json`` says ``"verified": false``.
"""
from __future__ import annotations

import copy
import time
from dataclasses import dataclass, replace
from pathlib import Path

from experiments.output import atomic_output_dir, provenance, write_json
from qftjax.config.toml_write import provenance_header
from qftjax.errors import QFTInputError


@dataclass(frozen=True)
class RetuneRequest:
    """A retune of the design and config of ``from_dir`` (a qftjax run, design or retune output)
    into ``out``."""
    from_dir: str
    out: str
    sets: tuple[str, ...] = ()          # KEY=VALUE config edits, applied in order
    param_file: str | None = None       # ArduPilot .param file for the ArduCopter baseline
    n_starts: int | None = None         # override design.tune.n_starts
    keep_if_verified: bool = False      # keep the previous design when it passes the new problem
    certify: bool = False               # also the Monte Carlo certificate into OUT/certify
    certify_n: int | None = None        # its samples (None: the config's [certify] n_samples)
    progress: bool = True
    compile_cache: str | None = None    # persistent JAX compilation cache (None: $QFTJAX_COMPILE_CACHE)


@dataclass(frozen=True)
class RetuneOutcome:
    result: dict                        # what OUT/retune.json holds
    out: Path

    @property
    def verified(self) -> bool:
        return bool(self.result["verified"])

    @property
    def exit_code(self) -> int:
        return 0 if self.verified else 1


def _prepare(args: RetuneRequest) -> dict:
    """Everything checked and parsed, before any computation."""
    from experiments import retune as rt
    from qftjax.config import parse_toml
    from sims.study import parse_study

    out = Path(args.out)
    prev = rt.find_previous(args.from_dir)
    if out.resolve() == Path(args.from_dir).resolve():
        raise QFTInputError("--out", args.out, "a directory other than --from (the previous run is kept)")
    sets = [rt.parse_set(s) for s in args.sets]
    if args.n_starts is not None and args.n_starts < 1:
        raise QFTInputError("--n-starts", args.n_starts, "an integer >= 1")
    if args.certify_n is not None and args.certify_n < 1:
        raise QFTInputError("--certify-n", args.certify_n, "an integer >= 1")
    if args.certify_n is not None and not args.certify:
        raise QFTInputError("--certify-n", args.certify_n, "used with --certify")
    prev_src = prev["config_source"]
    try:
        prev_raw = parse_toml(prev["config_text"], prev_src)
        prev_study = parse_study(copy.deepcopy(prev_raw), text=prev["config_text"], source=prev_src)
    except QFTInputError as exc:
        raise exc.in_file(prev_src) from None
    raw = copy.deepcopy(prev_raw)
    base_dir = None if prev_src.startswith("shipped:") else Path(prev_src).resolve().parent
    rt.resolve_param_file(raw, base_dir)
    where = f"{prev_src} + --set"
    changes = []
    for key, value in sets:
        try:
            changes.append(rt.apply_set(raw, key, value))
        except QFTInputError as exc:
            raise exc.in_file(where) from None
    param = rt.apply_param_file(raw, args.param_file) if args.param_file is not None else None
    edited = copy.deepcopy(raw)                 # the changed problem, before the warm-start design
    ws = rt.warm_start(raw, prev["design"])
    if args.n_starts is not None:
        raw["design"]["tune"]["n_starts"] = int(args.n_starts)
    header = (f"written by qftjax retune --from {args.from_dir}\nprevious config: {prev_src}\n"
              + "".join(f"--set {c['key']} = {c['new']!r}\n" for c in changes)
              + (f"--param-file {param['path']}\n" if param else "")
              + "[design] controller/prefilter: the previous design (the tuner's warm start)\n"
              + "(comments of the previous config are not kept)\n"
              + provenance_header(prev["config_text"]))
    try:
        text = rt.dumps_toml(raw, header)
    except QFTInputError as exc:
        raise exc.in_file(where) from None
    source = str(out / "config.toml")
    try:
        study = parse_study(parse_toml(text, source), text=text, source=source)  # ALL validation, first
        edited_study = parse_study(copy.deepcopy(edited), source=source)   # the same problem, hand design
    except QFTInputError as exc:
        raise exc.in_file(where) from None
    certify_setup = None
    if args.certify:
        from experiments.pipeline.certify import (
            CertifyOverrides,
            flat_seeds,
            with_certify_overrides,
        )
        from sims.montecarlo.certify import certify_seeds, check_fresh_seed
        cstudy = with_certify_overrides(study, CertifyOverrides(n_samples=args.certify_n))
        used = certify_seeds(cstudy)
        used.update(flat_seeds((prev["design"].get("provenance") or {}).get("seeds") or {}))
        check_fresh_seed(cstudy.certify.seed, used)
        certify_setup = (cstudy, used)
    return {"prev": prev, "prev_raw": prev_raw, "prev_study": prev_study, "raw": raw, "text": text,
            "study": study, "edited_study": edited_study, "edited_raw": edited, "changes": changes,
            "param": param, "warm": ws, "certify": certify_setup, "out": out}


def _tf(d):
    import numpy as np

    from qftjax.linear.tf import TransferFunction
    return None if d is None else TransferFunction(np.asarray(d["num"], float), np.asarray(d["den"], float))


def _previous_on_new(problem, prev_design: dict) -> dict:
    """The classical verifier's report of the previous design on the new problem."""
    from qftjax.verify import verify
    ver = verify(problem.plant, _tf(prev_design["controller"]), _tf(prev_design.get("prefilter")),
                 list(problem.specs), template_samples=problem.template_samples(),
                 design_omegas=problem.frequencies_rad_s, n_random=problem.verification.n_random,
                 seed=problem.verification.seed, n_freq=problem.verification.n_frequencies,
                 step_time_s=problem.verification.step_time_s, loop=problem.loop,
                 step_envelope=problem.verification.step_envelope,
                 nyquist_cross_check=problem.verification.nyquist_cross_check)
    return ver.to_json()


def retune(args: RetuneRequest) -> RetuneOutcome:
    """Every input checked (nothing computed yet), the previous design checked on the new
    problem, the new design (warm-started) verified and exported into ``OUT`` with
    ``retune.json``; with ``certify``, the certificate of a verified design into ``OUT/certify``."""
    from optimize.compile_cache import enable
    enable(args.compile_cache)
    import json

    from experiments import retune as rt
    from experiments.design_study import run_design

    t0 = time.perf_counter()
    s = _prepare(args)                              # every input checked: nothing computed yet
    prev, study, out = s["prev"], s["study"], s["out"]
    progress = args.progress
    change = rt.problem_change(s["prev_study"], s["prev_raw"], s["edited_study"], s["edited_raw"])
    print(f"retune {study.name}: from {prev['dir']} ({prev['kind']}); "
          + ("QFT problem changed: " + ", ".join(change["changed_qft_inputs"]) if change["qft_problem_changed"]
             else "QFT problem unchanged (simulator-only changes)"))
    if prev["config_sha256_matches"] is False:
        print(f"  note: the previous config {prev['config_source']} changed since that run (SHA-256 differs); "
              "it is the base of this retune")
    tp = time.perf_counter()
    prev_on_new = _previous_on_new(study.problem, prev["design"])
    t_prev_check = time.perf_counter() - tp
    keep = bool(args.keep_if_verified and prev_on_new["passed"])
    problem = replace(study.problem, tune=None) if keep else study.problem
    with atomic_output_dir(out) as tmp:
        (tmp / "config.toml").write_text(s["text"])
        (tmp / "design").mkdir()
        design = run_design(problem, tmp / "design", progress=progress)
        ver = json.loads((tmp / "design" / "verification.json").read_text())
        write_json(tmp / "design" / "previous_on_new_problem.json", prev_on_new)
        passed = bool(design["passed"])
        ws = rt.warm_start_record(design, "kept the previous design: it passes verification on the new problem "
                                  "(--keep-if-verified), no tuning" if keep else None)
        ws.update(previous_passes_new_problem=bool(prev_on_new["passed"]), kept_previous=keep,
                  previous_check_time_s=t_prev_check)
        prev_fig = rt.key_figures(prev["design"], prev["verification"])
        new_fig = rt.key_figures(design, ver)
        result = {
            "verified": passed,
            "status": "verified" if passed else "FAILED verification (outputs written for inspection; "
                                                 "nothing exported)",
            "exit_code": 0 if passed else 1,
            "from": {"dir": prev["dir"], "kind": prev["kind"], "design": prev["design_path"],
                     "config_source": prev["config_source"], "config_sha256": prev["config_sha256"],
                     "config_sha256_recorded": prev["config_sha256_recorded"],
                     "config_unchanged_since_run": prev["config_sha256_matches"]},
            "config": str(out / "config.toml"), "config_sha256": study.sha256,
            "set": s["changes"], "param_file": None if s["param"] is None else s["param"]["path"],
            "param_file_effect": s["param"],
            "problem_change": change,
            "warm_start": {**s["warm"], **ws},
            "previous_design_on_new_problem": rt.key_figures(prev["design"], prev_on_new),
            "controller": rt.coefficient_diff(prev["design"]["controller"], design["controller"]),
            "prefilter": rt.coefficient_diff(prev["design"].get("prefilter"), design["prefilter"]),
            "key_figures": rt.figures_diff(prev_fig, new_fig),
            "exports": [f"design/{e}" for e in design.get("exports", [])],
            "certify": None,
            "payload_note": ("there is no payload key: a payload is a new vehicle.mass (simulator: hover thrust, "
                             "fuzzy z universe) and, for the QFT attitude problem, the inertia it adds "
                             "(vehicle.iyy / vehicle.ixx), which you give; none is derived from the mass"),
            "provenance": provenance(study),
        }
        result["wall_time_s"] = time.perf_counter() - t0
        write_json(tmp / "retune.json", result)
    if args.certify:
        result["certify"] = _certify(s, design, out, args) if passed else {
            "skipped": "the new design failed verification"}
        result["wall_time_s"] = time.perf_counter() - t0
        write_json(out / "retune.json", result)
    return RetuneOutcome(result=result, out=out)


def _certify(s: dict, design: dict, out: Path, args: RetuneRequest) -> dict:
    """Monte Carlo certificate of the new design into OUT/certify (as ``qftjax certify``)."""
    from experiments.pipeline.certify import CertifyJob, write_certificate
    cstudy, used = s["certify"]
    cstudy = cstudy.with_design(_tf(design["controller"]), _tf(design["prefilter"]))
    outcome = write_certificate(CertifyJob(study=cstudy, used_seeds=used, out=out / "certify",
                                           design_source=str(out / "design" / "design.json"),
                                           progress=args.progress, worst_case=False, started=time.time()))
    import json
    c = json.loads((out / "certify" / "certificate.json").read_text())
    return {"dir": str(out / "certify"), "certified": bool(c.get("certified")), "exit_code": outcome.exit_code,
            "n_samples": c.get("n_samples"), "n_failures": c.get("n_failures"),
            "violation_upper_bound": c.get("violation_upper_bound"), "epsilon": c.get("epsilon"),
            "statement": c.get("statement")}


def _fmt(v) -> str:
    return "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))


def summary_lines(r: dict, out: Path) -> list[str]:
    """The retune's result (``retune.json``) in a few lines: the controller and key figures
    before -> after, the warm start, the certificate, the verdict."""
    lines = []
    c = r["controller"]
    kf = r["key_figures"]
    lines.append(f"  controller num {_fmt_list(c['previous']['num'])} -> {_fmt_list(c['new']['num'])} "
          f"(max relative change {_fmt(c.get('max_rel_diff'))})")
    hf = kf.get("controller_hf_gain", {})
    lines.append(f"  HF gain {_fmt(hf.get('previous'))} -> {_fmt(hf.get('new'))}")
    for loop in ("continuous", "sampled"):
        f = kf.get(loop)
        if not f:
            continue
        pm, sm = f.get("min_phase_margin_deg", {}), f.get("min_spec_margin_db", {})
        lines.append(f"  {loop}: passed {_fmt(f.get('passed', {}).get('previous'))} -> {_fmt(f.get('passed', {}).get('new'))}, "
              f"min PM {_fmt(pm.get('previous'))} -> {_fmt(pm.get('new'))} deg, "
              f"min spec margin {_fmt(sm.get('previous'))} -> {_fmt(sm.get('new'))} dB")
    w = r["warm_start"]
    lines.append(f"  warm start: previous design {'passes' if w['previous_passes_new_problem'] else 'fails'} the new problem; "
          + ("kept (no tuning)" if w["kept_previous"] else
             f"tuned, reference start {'used' if w.get('used') else 'not used'}"))
    if r.get("certify"):
        cz = r["certify"]
        lines.append("  certificate: " + (cz.get("skipped") or f"{'CERTIFIED' if cz['certified'] else 'NOT certified'}: "
                                                       f"{cz.get('statement')}"))
    verdict = "VERIFIED" if r["verified"] else "FAILED verification"
    lines.append(f"retune: new design {verdict}; "
          + (f"exports {', '.join(r['exports'])}; " if r["exports"] else "")
          + f"results in {out / 'retune.json'}")
    return lines


def _fmt_list(v) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
