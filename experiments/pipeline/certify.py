"""The Monte Carlo (epsilon, beta) robustness certificate of a design on fresh samples (vehicle
box x wind) never used to design or tune it.

:func:`certify` is ``qftjax certify`` (a config's design, a given design.json/tuning.json, or the
config's structure tuned first); :func:`write_certificate` certifies one chosen design into a
directory (``qftjax certify``, the certify stage of ``qftjax run`` through :func:`stage_certify`,
and ``qftjax retune --certify``). Re-running into the same directory resumes from its sample
chunks.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from experiments.output import atomic_output_dir, write_json
from experiments.pipeline.records import StageResult
from qftjax.errors import QFTInputError

if TYPE_CHECKING:
    from experiments.pipeline.run import Run


@dataclass(frozen=True)
class CertifyOverrides:
    """``[certify]`` keys given on the command line; None keeps the config's value."""
    n_samples: int | None = None
    epsilon: float | None = None
    beta: float | None = None
    seed: int | None = None
    chunk_size: int | None = None
    executor: str | None = None     # local | ray
    address: str | None = None      # Ray cluster address


@dataclass(frozen=True)
class CertifyRequest:
    """``qftjax certify``: the certificate of a config's design into ``out``."""
    out: str
    config: str = "paper"
    design: str | None = None       # design.json/tuning.json (or a directory holding one); None: the config's
    overrides: CertifyOverrides = field(default_factory=CertifyOverrides)
    worst_case: bool = True         # the adversarial worst-case search (hanging mass)
    progress: bool = True


@dataclass(frozen=True)
class CertifyJob:
    """One certificate of the design ``study`` flies (its ``[certify]`` section: samples, epsilon,
    beta, seed, requirements, executor) into ``out``: ``used_seeds`` are the seeds the certificate's
    seed must differ from (recorded in the certificate), ``design_source`` says where the design
    came from; ``started`` (``time.time()``) is the start of the wall time recorded (None: now)."""
    study: Any
    used_seeds: dict
    out: Path
    design_source: str
    progress: bool = True
    worst_case: bool = True
    started: float | None = None


@dataclass(frozen=True)
class CertifyOutcome:
    certified: bool
    statement: str
    out: Path

    @property
    def exit_code(self) -> int:
        return 0 if self.certified else 1


def with_certify_overrides(study, overrides: CertifyOverrides):
    """``study`` with its ``[certify]`` section overridden (checked; a bad value is refused
    naming the ``qftjax certify`` flag)."""
    from sims.montecarlo.config import CertifyConfig
    d = study.certify.to_json()
    for k, v in (("n_samples", overrides.n_samples), ("epsilon", overrides.epsilon), ("beta", overrides.beta),
                 ("seed", overrides.seed), ("chunk_size", overrides.chunk_size),
                 ("executor", overrides.executor), ("address", overrides.address)):
        if v is not None:
            d[k] = v
    d = {k: v for k, v in d.items() if v is not None}
    flag = {"n_samples": "--n", "epsilon": "--eps", "beta": "--beta", "seed": "--seed",
            "chunk_size": "--chunk-size", "address": "--address"}
    try:
        return replace(study, certify=CertifyConfig.from_dict(d))
    except QFTInputError as e:
        k = e.field.split(".")[-1]
        raise QFTInputError(flag.get(k, e.field), e.value, e.allowed) from None


def _design_from(path: str | None, study):
    """(controller, prefilter, recorded seeds, source) of the design to certify."""
    from qftjax.linear.tf import TransferFunction
    if path is None:
        return None
    p = Path(path)
    if p.is_dir():
        for name in ("design.json", "design/design.json", "tuning.json", "tune/tuning.json"):
            if (p / name).is_file():
                p = p / name
                break
    if not p.is_file():
        raise QFTInputError("--design", path, "a design.json/tuning.json file or a directory holding one")
    try:
        d = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise QFTInputError("--design", str(p), "a JSON file written by qftjax design, run or tune") from None
    src = d.get("design", d)
    c = src.get("controller") or (src.get("final", {}) or {}).get("controller")
    if not (isinstance(c, dict) and "num" in c and "den" in c):
        raise QFTInputError("--design", str(p), "a JSON with a controller {num, den}")
    f = src.get("prefilter")
    tfc = lambda t: TransferFunction(np.asarray(t["num"], float), np.asarray(t["den"], float))
    seeds = dict(d.get("seeds") or {})
    seeds.update((d.get("provenance") or {}).get("seeds") or {})   # design.json records them there
    return tfc(c), (tfc(f) if isinstance(f, dict) else None), seeds, str(p)


def flat_seeds(seeds: dict, prefix="recorded") -> dict:
    """A (nested) record of seeds as {"<prefix>.<dotted key>": seed or list of seeds}."""
    out = {}
    for k, v in (seeds or {}).items():
        if isinstance(v, dict):
            out.update(flat_seeds(v, f"{prefix}.{k}"))
        elif isinstance(v, (int, list, tuple)) and not isinstance(v, bool):
            out[f"{prefix}.{k}"] = v
    return out


def certify(req: CertifyRequest) -> CertifyOutcome:
    """Every input checked (the seed fresh against the design, scenario, tuning and recorded
    seeds), the design chosen (given, the config's, or the config's structure tuned first into
    ``OUT/design``), then :func:`write_certificate`."""
    from optimize.joint.config import tuning_config
    from sims.montecarlo.certify import certify_seeds, check_fresh_seed
    from sims.study import load_study
    study = with_certify_overrides(load_study(req.config), req.overrides)  # every input checked before any work
    used = certify_seeds(study)
    used.update({f"tuning.seeds.{k}": v for k, v in tuning_config(study).seeds.items()})   # as config check
    given = _design_from(req.design, study)
    if given is not None:
        used.update(flat_seeds(given[2]))
    try:
        check_fresh_seed(study.certify.seed, used)
    except QFTInputError as exc:
        raise exc.in_file(study.source) from None
    if study.certify.executor == "ray":
        from qftjax.optional import require_installed
        require_installed("ray", "--executor ray (the certificate's chunks as Ray tasks)")
    out = Path(req.out)
    t0 = time.time()
    design_note = "config"
    if given is not None:
        study = study.with_design(given[0], given[1])
        design_note = given[3]
    elif study.problem.tune is not None:
        study, design_note = _tuned(study, out, req.progress)
    return write_certificate(CertifyJob(study=study, used_seeds=used, out=out, design_source=design_note,
                                        progress=req.progress, worst_case=req.worst_case, started=t0))


def _tuned(study, out: Path, progress: bool):
    """Tune the config's structure (as `qftjax design` does), kept under OUT/design for resume."""
    from experiments.design_study import run_design
    from qftjax.linear.tf import TransferFunction
    ddir = out / "design"
    dj = ddir / "design.json"
    if dj.is_file() and json.loads(dj.read_text()).get("config_sha256") == study.sha256:
        d = json.loads(dj.read_text())
    else:
        with atomic_output_dir(ddir) as tmp:
            d = run_design(study.problem, tmp, progress=progress)
    if not d["passed"]:
        raise QFTInputError("design", study.source, "a design that passes classical verification "
                            "(the tuned design failed it; see design/verification.json)")
    tfc = lambda t: TransferFunction(np.asarray(t["num"], float), np.asarray(t["den"], float))
    return study.with_design(tfc(d["controller"]), tfc(d["prefilter"]) if d.get("prefilter") else None), str(dj)


def _design_hash(study) -> str:
    p = study.problem
    blob = json.dumps([np.asarray(p.controller.num).tolist(), np.asarray(p.controller.den).tolist(),
                       None if p.prefilter is None else [np.asarray(p.prefilter.num).tolist(),
                                                         np.asarray(p.prefilter.den).tolist()]])
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def write_certificate(job: CertifyJob) -> CertifyOutcome:
    """Run (or resume, from ``OUT/.samples``) the certificate's samples, then write
    ``OUT/certificate.json`` and ``OUT/report`` (certificate, histograms, failures in parameter
    space, the worst hanging-mass histories, samples.csv); prints the verdict.

    Memory does not grow with the sample count: each chunk is written to the store and dropped
    as it arrives, and every figure (counts, summaries, histograms, the scatter's points: at most
    :data:`MAX_SCATTER_POINTS` a colour, every k-th beyond, samples.csv) is reduced from the store
    one chunk at a time (:mod:`sims.montecarlo.reduce`); ``resources.peak_rss_mib`` records this
    process's peak."""
    from qftjax.stats import certificate_statement
    from sims.montecarlo.certify import DRAWS_SCHEME, excluded_seeds, run_certificate
    from sims.montecarlo.reduce import reduce_samples
    from sims.montecarlo.store import ChunkStore, IncompleteStore
    study, used, out = job.study, job.used_seeds, job.out
    t0 = time.time() if job.started is None else job.started
    cfg = study.certify
    n = cfg.sample_count
    dh = _design_hash(study)
    run_hash = hashlib.sha256(f"{study.sha256}|{dh}|{n}|{cfg.seed}|{cfg.requirements}|{DRAWS_SCHEME}".encode()
                              ).hexdigest()[:16]
    store = ChunkStore(out / ".samples", run_hash)
    bar = None
    if job.progress:
        from tqdm import tqdm
        bar = tqdm(total=n, desc="certify", unit="sample")

    def progress(done, total, fails):
        if bar is not None:
            from qftjax.stats import clopper_pearson_upper
            bar.n = done
            ub = clopper_pearson_upper(fails, done, cfg.beta) if done else 1.0
            bar.set_postfix(failures=fails, upper_bound=f"{ub:.3g}")
            bar.refresh()
    try:
        for attempt in range(3):     # a chunk failing its check when read back is computed again
            run_certificate(study, n, cfg.seed, store, cfg.executor, cfg.address, progress, collect=False)
            try:
                red = reduce_samples(store, n, cfg.requirements)     # one chunk in memory at a time
                break
            except IncompleteStore:
                if attempt == 2:
                    raise
    finally:
        if bar is not None:
            bar.close()
    k = red.n_failures
    cert = certificate_statement(k, n, cfg.epsilon, cfg.beta)
    worst = None
    if job.worst_case and "hanging_mass" in cfg.requirements and cfg.worst_case_starts > 0:
        from sims.montecarlo.worst_case import hanging_mass_worst_case
        worst = hanging_mass_worst_case(study, cfg.worst_case_starts, cfg.worst_case_steps, seed=cfg.seed)
    from experiments.output import provenance
    result = dict(cert, failures_per_requirement=dict(red.failures), requirements=list(cfg.requirements),
                  thresholds=cfg.to_json(),
                  seeds={"certify": cfg.seed, "refused_if_equal_to": used,
                         "excluded_seeds": excluded_seeds(used)},
                  design_hash=dh, design_source=job.design_source, config_sha256=study.sha256,
                  executor=cfg.executor, wall_time_s=time.time() - t0, worst_case_search=worst,
                  metrics_summary=red.summary(), provenance=provenance(study),
                  note="samples are fresh draws (vehicle box x wind) never used for design or tuning; "
                       "vehicle, wind and thresholds are [RECON] unless marked [PAPER]")
    with atomic_output_dir(out / "report") as tmp:
        figures = _report_pass(store, n, red, tmp / "samples.csv")   # the CSV written as the chunks are read
        _plots(figures, cfg, tmp)
        if "hanging_peak_deg" in red.columns and red.top:
            _worst_histories(study, n, cfg, [i for i, _ in red.top], tmp)
        result["resources"] = {"peak_rss_mib": peak_rss_mib(),
                               "what": "peak resident memory of this process (with --executor ray the driver: "
                                       "each Ray worker is a process of its own)",
                               "chunk_size": cfg.chunk_size}
        write_json(tmp / "certificate.json", result)
    write_json(out / "certificate.json", result)
    verdict = "CERTIFIED" if cert["certified"] else "NOT certified"
    print(f"{study.name}: {verdict}: {cert['statement']}; results in {out}")
    return CertifyOutcome(certified=bool(cert["certified"]), statement=cert["statement"], out=out)


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far (MiB)."""
    import resource
    import sys
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 2 ** 20 if sys.platform == "darwin" else r / 1024     # bytes on macOS, KiB on Linux


@dataclass(frozen=True)
class CertifyStageResult(StageResult):
    """``certify/stage.json``: the certificate's verdict and figures (the whole certificate is
    ``certify/certificate.json``)."""
    certified: bool | None = None
    n_samples: int | None = None
    n_failures: int | None = None
    epsilon: float | None = None
    beta: float | None = None
    violation_upper_bound: float | None = None
    statement: str | None = None
    failures_per_requirement: dict | None = None
    worst_case_search: dict | None = None
    design_hash: str | None = None


def stage_certify(run: Run, tmp: Path) -> CertifyStageResult:
    """The certificate of the flown design (the seeds the tuning recorded refused too); its
    samples resume from the stage's work directory."""
    from experiments.pipeline.tune import TuneResult
    from sims.montecarlo.certify import certify_seeds, check_fresh_seed
    study = run.flown_study()
    used = certify_seeds(study)
    tune = run.result("tune", TuneResult)
    for k, v in ((tune.seeds if tune is not None else None) or {}).items():
        used[f"tuning.seeds.{k}"] = v
    check_fresh_seed(study.certify.seed, used)
    work = run.work("certify")
    write_certificate(CertifyJob(study=study, used_seeds=used, out=work, design_source="flown design of this run",
                                 progress=run.progress, worst_case=True))
    cert = json.loads((work / "certificate.json").read_text())
    shutil.copytree(work / "report", tmp, dirs_exist_ok=True)
    return CertifyStageResult(**{k: cert.get(k) for k in ("certified", "n_samples", "n_failures", "epsilon", "beta",
                                                         "violation_upper_bound", "statement",
                                                         "failures_per_requirement", "worst_case_search",
                                                         "design_hash")})


MAX_SCATTER_POINTS = 5000     # per colour in failures_scatter.png: every k-th sample beyond this


@dataclass
class _Figures:
    """What the report's plots draw, reduced from the store (memory independent of n)."""
    n: int
    n_failures: int
    hists: dict                  # metric -> Histogram (40 bins)
    params: list                 # the scatter's columns (varying vehicle parameters, wind speed)
    diag: dict                   # param -> Histogram (20 bins)
    passing: Any                 # Thinned rows of the passing samples
    failing: Any                 # Thinned rows of the failing samples


def _report_pass(store, n: int, red, csv_path: Path) -> _Figures:
    """One pass over the store in sample order: ``samples.csv`` written chunk by chunk (every
    1-D column), the histogram counts and the (thinned) scatter points."""
    from sims.montecarlo.reduce import Histogram, Thinned
    cols0 = red.columns
    metrics = [k for k, (dt, nd) in cols0.items() if np.dtype(dt).kind == "f" and not k.startswith("param_")
               and not k.startswith("wind_")]
    hists = {k: Histogram(red.stats[k].edges(40)) for k in metrics if k in red.stats}
    params = [k for k in cols0 if k.startswith("param_") and k in red.stats
              and red.stats[k].hi - red.stats[k].lo > 0]
    params += ["wind_speed_m_s"]
    diag = {k: Histogram(red.stats[k].edges(20)) for k in params}
    passing = Thinned(n - red.n_failures, MAX_SCATTER_POINTS, params)
    failing = Thinned(red.n_failures, MAX_SCATTER_POINTS, params)
    keys = [k for k, (_, nd) in cols0.items() if nd == 1]
    with open(csv_path, "w") as fh:
        fh.write(",".join(keys))
        for _, _, cols in store.iter_chunks(n):
            for k, h in hists.items():
                h.add(cols[k])
            for k, h in diag.items():
                h.add(cols[k])
            fail = ~np.asarray(cols["passed"], bool)
            passing.add(cols, ~fail)
            failing.add(cols, fail)
            text = [_strs(cols[k]) for k in keys]
            fh.write("".join("\n" + ",".join(row) for row in zip(*text)))
        fh.write("\n")
    return _Figures(n, red.n_failures, hists, params, diag, passing, failing)


def _strs(v) -> list:
    """``str`` of each element as NumPy prints the scalar (float64, integer and bool scalars print
    as the Python numbers do, so those go through ``tolist``; float32 keeps its short form)."""
    a = np.asarray(v)
    if a.dtype.kind in "biu" or a.dtype == np.float64:
        return list(map(str, a.tolist()))
    return [str(x) for x in a]


_THRESH = {"hanging_peak_deg": "hanging_peak_deg", "hanging_recovery_s": "hanging_recovery_s",
           "step_envelope_violation": "step_envelope_tol", "square_sat_fraction": "max_sat_fraction"}


def _bars(ax, h, color):
    """The histogram ``ax.hist(values, bins)`` draws, from its counts."""
    ax.hist(h.edges[:-1], bins=h.edges, weights=h.counts, color=color)


def _plots(figs: _Figures, cfg, out: Path):
    from matplotlib.figure import Figure
    metrics = list(figs.hists)
    n = len(metrics)
    if n:
        ncol = 4
        fig = Figure(figsize=(4 * ncol, 2.6 * (-(-n // ncol))))
        axs = fig.subplots(-(-n // ncol), ncol, squeeze=False).ravel()
        thr = dict(_THRESH)
        for i, a in enumerate("xyz"):
            thr[f"square_pos_aad_{a}_m"] = ("square_pos_aad_m", i)
        for i, a in enumerate(("roll", "pitch")):
            thr[f"square_att_aad_{a}_deg"] = ("square_att_aad_deg", i)
        for ax, k in zip(axs, metrics):
            _bars(ax, figs.hists[k], "0.4")
            t = thr.get(k)
            if t is not None:
                val = getattr(cfg, t) if isinstance(t, str) else getattr(cfg, t[0])[t[1]]
                ax.axvline(val, color="r", lw=1.2, label="threshold")
            if k.endswith("_margin_db"):
                ax.axvline(cfg.freq_margin_db, color="r", lw=1.2)
            ax.set_title(k, fontsize=7)
        for ax in axs[n:]:
            ax.set_axis_off()
        fig.suptitle("Monte Carlo metrics (red: threshold) — [RECON] configuration", fontsize=9)
        fig.tight_layout()
        fig.savefig(out / "histograms.png", dpi=90)
    params = figs.params
    m = len(params)
    fig = Figure(figsize=(2.2 * m, 2.2 * m))
    axs = fig.subplots(m, m, squeeze=False)
    ok, bad = figs.passing, figs.failing
    for i, a in enumerate(params):
        for j, b in enumerate(params):
            ax = axs[i, j]
            if i == j:
                _bars(ax, figs.diag[a], "0.6")
            else:
                ax.scatter(ok.column(b), ok.column(a), s=2, c="0.6")
                ax.scatter(bad.column(b), bad.column(a), s=4, c="r")
            if i == m - 1:
                ax.set_xlabel(b.replace("param_", ""), fontsize=7)
            if j == 0:
                ax.set_ylabel(a.replace("param_", ""), fontsize=7)
            ax.tick_params(labelsize=5)
    thin = [f"1 in {t.stride} of the {what} samples drawn" for t, what in ((ok, "passing"), (bad, "failing"))
            if t.stride > 1]
    fig.suptitle(f"failing samples (red, {figs.n_failures} of {figs.n}) in parameter space"
                 + (f" ({'; '.join(thin)})" if thin else ""), fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "failures_scatter.png", dpi=90)


def _worst_histories(study, n, cfg, worst, out: Path):
    """The samples ``worst`` (those of the largest hanging-mass peak), re-simulated: attitude
    error over time."""
    from matplotlib.figure import Figure

    from sims.montecarlo.certify import hanging_mass_histories
    h = hanging_mass_histories(study, n, cfg.seed, np.asarray(worst, int))
    fig = Figure(figsize=(8, 4))
    ax = fig.subplots()
    for i, s in enumerate(h["samples"]):
        ax.plot(h["t"], h["error_deg"][i], lw=1, label=f"sample {int(s)}")
    ax.axhline(cfg.hanging_peak_deg, color="r", ls="--", lw=1, label="peak threshold")
    ax.axhline(-cfg.hanging_peak_deg, color="r", ls="--", lw=1)
    ax.axvline(h["onset_s"], color="0.5", ls=":", lw=1, label="string taut")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("disturbed-axis attitude error (deg)")
    ax.set_title("hanging mass on the gimbal: the worst samples of the run ([RECON] configuration)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "worst_cases_hanging_mass.png", dpi=100)
