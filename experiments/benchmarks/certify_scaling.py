"""Certificate scaling: peak memory and samples/s of ``qftjax certify`` against the sample count
(local executor and a local Ray cluster), the time of the ε = 1e-4, β = 1e-6 certificate
(138,149 samples) projected on N workers, and the peak memory of ``qftjax sweep`` against the
family size.

Every measured point is a fresh ``python -m experiments.cli certify`` (or ``sweep``) process,
the real command path, with a fixed chunk size. Memory: the peak resident set (``VmHWM``) of the
command's process (the driver) and, with Ray, of each Ray worker process (the command's
descendants named ``default_worker.py``/``ray::IDLE``/``ray::<task>``), sampled from ``/proc``
every 0.2 s; the driver's is also its exact ``ru_maxrss`` (``wait4``; with Ray that value is the
largest of the driver and the Ray processes it reaped) and the ``resources.peak_rss_mib`` the
certificate records. Throughput: steady samples/s from the chunk files' write times
(``OUT/.samples``: the samples of every chunk after each worker's first, over the time from that
first completion to the last), and the overall rate (samples / process wall time, start-up and
compilation included).

The memory series flies a shortened paper certificate (the full one flies ~90 s of missions a
sample: 1.4e4 samples would take an hour here): ``sims/configs/paper.toml`` with
:data:`SHORTENED` changed and ``[design.tune]`` dropped (the config's hand design is certified,
no tuning), every requirement class still checked: step 1.25 s (one 5° step of 0.5 s and back,
after 0.25 s), hanging mass 2.5 s (release at 0.3 s, hang 0.3 s, removal 0.3 s), the square
mission a 1 m square with 0.25 s holds, jerk 10 m/s³ and 0.25 m corner radius (~8 s), the
frequency checks on 100 instead of 400 frequencies. The certificate's seed is
:data:`SEED`, this benchmark's only (timings and memory; no outcome is looked at: the config's
hand design fails its frequency-domain specs on every sample, so every sample fails, which
costs the report the same as passing ones: the scatter thins either colour alike).
``qftjax.stats.zero_failure_sample_size(1e-4, 1e-6)`` is 138,149 ((1 - 1e-4)^138148 is still
above 1e-6), the size the projection uses.

The samples/s of the FULL paper certificate (``paper.toml``, hand design, every class, its
chunk size) are measured separately on a few chunks (local: 4, the first excluded; Ray, 2
workers: 8, the first half excluded), and the projection is built from them:
per-worker rate = (2-worker Ray rate) / 2, i.e. linear scaling in N at the measured 2-worker
rate, plus the measured start-up (process, Ray, compilation: the first chunk's extra time),
with chunks dealt in waves of N. The local executor's rate (one process, XLA's threads on every
core) is reported beside it.

All measured processes share a persistent compilation cache in the run's temporary directory
(``--compile-cache`` and ``JAX_COMPILATION_CACHE_DIR`` for the Ray workers; ``qftjax bench``
turns the user's cache off, this one is the benchmark's own), filled by one warm-up run first,
so every measured process loads the same compiled programs (none compiles, so the peaks compare
like with like; the cold compile is in the warm-up row). The machine may be shared: load
averages are recorded with every row (memory is not load sensitive, samples/s is).
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

NAME = "certify_scaling"
SEED = 61357            # this benchmark's certificate seed (no design, tuning or study seed)
CHUNK = 128             # samples per chunk of the memory series (the paper config's chunk size)
COUNTS = (1_000, 10_000, 14_000)
QUICK_COUNTS = (32, 96)
QUICK_CHUNK = 16
SWEEP_MEMBERS = (16, 64, 256)
QUICK_SWEEP_MEMBERS = (2, 4)
SWEEP_ARGS = ("--config", "textbook_integrator", "--n-starts", "2")
SWEEP_KEY = "plant.parameters.k.range.1"
WORKERS = (1, 2, 8, 32, 128)
FLAT_TOL = 0.10         # "memory flat": peak at the largest count within 10 % of the smallest's
SHORTENED = {
    "scenarios.step.amplitudes_deg": [5.0], "scenarios.step.step_s": 0.5, "scenarios.step.lead_s": 0.25,
    "scenarios.disturbance.release_s": 0.3, "scenarios.disturbance.hang_s": 0.3,
    "scenarios.disturbance.removal_s": 0.3, "scenarios.disturbance.duration_s": 2.5,
    "scenarios.square.side_m": 1.0, "scenarios.square.start_hold_s": 0.25, "scenarios.square.end_hold_s": 0.25,
    "scenarios.square.jerk_m_s3": 10.0, "scenarios.square.radius_m": 0.25,
    "verification.n_frequencies": 100,
}
ROOT = Path(__file__).resolve().parents[2]


def _load() -> list:
    return [round(x, 2) for x in os.getloadavg()]


def config_text(edits: dict | None = None) -> str:
    """``paper.toml`` without ``[design.tune]`` (its hand design certified) and with ``edits``."""
    import tomllib

    from qftjax.config import shipped_config_text
    from qftjax.config.toml_write import dumps, set_dotted
    from sims.study import STUDY_PRESETS
    raw = tomllib.loads(shipped_config_text("paper", STUDY_PRESETS))
    raw["design"].pop("tune", None)
    for k, v in (edits or {}).items():
        set_dotted(raw, k, v, "certify_scaling")
    return dumps(raw)


# ---- measuring one process -------------------------------------------------------------------

def _status_kib(pid: int, key: str) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for ln in fh:
                if ln.startswith(key + ":"):
                    return int(ln.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _children() -> dict:
    """{ppid: [pid, ...]} of every process now."""
    out: dict = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        out.setdefault(ppid, []).append(int(d))
    return out


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def _is_ray_worker(cmd: str) -> bool:
    """A Ray worker process: ``python .../default_worker.py ...`` at start, then ``ray::IDLE`` or
    ``ray::<task>`` (not Ray's own ``ray::DashboardAgent``/``ray::RuntimeEnvAgent``, nor the
    raylet, whose arguments name the worker command)."""
    tokens = cmd.split()
    if not tokens:
        return False
    if any(t.endswith("default_worker.py") for t in tokens[:3]):
        return True
    return tokens[0].startswith("ray::") and not tokens[0].endswith("Agent")


class _TreeSampler(threading.Thread):
    """Peak VmHWM (KiB) of a process and each of its descendants, sampled every ``period`` s."""

    def __init__(self, pid: int, period: float = 0.2):
        super().__init__(daemon=True)
        self.pid, self.period = pid, period
        self.peak: dict = {}      # pid -> KiB
        self.kind: dict = {}      # pid -> driver | ray_worker | other
        self.names: dict = {}     # pid -> its command line's start (the last seen)
        self._halt = threading.Event()
        self.error: str | None = None

    def run(self):
        while not self._halt.is_set():
            try:
                self.sample()
            except Exception as exc:      # recorded with the measurement (a partial peak is not one)
                self.error = repr(exc)
                return
            self._halt.wait(self.period)

    def sample(self):
        kids = _children()
        todo, seen = [self.pid], []
        while todo:
            p = todo.pop()
            seen.append(p)
            todo += kids.get(p, [])
        for p in seen:
            v = _status_kib(p, "VmHWM")
            if v is None:
                continue
            self.peak[p] = max(self.peak.get(p, 0), v)
            if p == self.pid:
                self.kind[p] = "driver"
            else:
                cmd = _cmdline(p)
                if cmd:
                    self.names[p] = cmd[:60]
                if self.kind.get(p) != "ray_worker":
                    self.kind[p] = "ray_worker" if _is_ray_worker(cmd) else "other"

    def stop(self):
        self._halt.set()
        self.join(timeout=5)


def _measure(cmd: list, env: dict, timeout_s: float) -> dict:
    """Run ``cmd`` (cwd: the repository) to its end, sampling its process tree's memory."""
    l0, t0 = _load(), time.perf_counter()
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    s = _TreeSampler(p.pid)
    s.start()
    out: list = []
    err: list = []
    readers = [threading.Thread(target=lambda f=f, b=b: b.append(f.read()), daemon=True)
               for f, b in ((p.stdout, out), (p.stderr, err))]
    for r in readers:
        r.start()
    deadline = time.monotonic() + timeout_s
    while True:
        pid, status, rusage = os.wait4(p.pid, os.WNOHANG)
        if pid:
            rc = os.waitstatus_to_exitcode(status)
            break
        if time.monotonic() > deadline:
            p.kill()
            _, status, rusage = os.wait4(p.pid, 0)
            rc = 124
            break
        time.sleep(0.05)
    p.returncode = rc
    wall = time.perf_counter() - t0
    s.stop()
    for r in readers:
        r.join(timeout=10)
    ray_procs = sorted(((v / 1024, s.names.get(q, "")) for q, v in s.peak.items() if s.kind.get(q) == "ray_worker"),
                       reverse=True)
    return {"exit_code": rc, "wall_s": wall, "load_before": l0, "load_after": _load(),
            "driver_peak_rss_mib_sampled": s.peak.get(p.pid, 0) / 1024,
            "wait4_max_rss_mib": rusage.ru_maxrss / 1024,
            "ray_worker_peak_rss_mib": [v for v, _ in ray_procs], "ray_worker_names": [nm for _, nm in ray_procs],
            "other_descendants_peak_rss_mib": round(sum(v for q, v in s.peak.items()
                                                        if s.kind.get(q) == "other") / 1024, 1),
            "sampler_error": s.error,
            "stderr_tail": "".join(err)[-1500:] if rc not in (0, 1) else "",
            "stdout_tail": "".join(out)[-300:]}


def _env(cache: Path) -> dict:
    env = {**os.environ, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu"),
           # the Ray workers too (they inherit the driver's environment)
           "JAX_COMPILATION_CACHE_DIR": str(cache), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.2",
           "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0", "QFTJAX_COMPILE_CACHE": str(cache)}
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def chunk_rate(samples_dir: Path, workers: int) -> dict:
    """Steady samples/s from the chunk files' write times: the samples of every chunk after the
    first k completions over the time from the k-th completion to the last, k = ``workers`` for
    one worker, else the later of the ``workers``-th and the middle completion (the workers start
    at different times: each one's first chunk carries its start-up)."""
    pat = re.compile(r"chunk_(\d{9})_(\d{9})\.parquet$")
    rows = sorted((p.stat().st_mtime_ns / 1e9, int(m.group(2)) - int(m.group(1)))
                  for p in samples_dir.iterdir() if (m := pat.match(p.name)))
    out: dict = {"n_chunks": len(rows)}
    k = workers if workers <= 1 else max(workers, len(rows) // 2)
    if len(rows) > k:
        t, sizes = [r[0] for r in rows], [r[1] for r in rows]
        dt = t[-1] - t[k - 1]
        out["steady_from_completion"] = k
        out["steady_samples"] = sum(sizes[k:])
        out["steady_s"] = dt
        out["samples_per_s_steady"] = out["steady_samples"] / dt if dt > 0 else None
        out["t_first_completions"] = t[workers - 1]      # time.time() of the workers-th chunk written
    return out


def certify_point(config: Path, n: int, chunk: int, executor: str, work: Path, cache: Path,
                  timeout_s: float) -> dict:
    """One ``qftjax certify`` process: n samples, fixed chunk size, no worst-case search."""
    out = work / f"cert_{executor}_{n}"
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "experiments.cli", "certify", "--config", str(config), "--out", str(out),
           "--n", str(n), "--seed", str(SEED), "--chunk-size", str(chunk), "--executor", executor,
           "--no-worst-case", "--no-progress", "--compile-cache", str(cache)]
    t_start = time.time()
    m = _measure(cmd, _env(cache), timeout_s)
    row = {"executor": executor, "n_samples": n, "chunk_size": chunk, **m}
    workers = 1 if executor == "local" else min(os.cpu_count() or 1, -(-n // chunk))   # a local Ray: one a CPU
    row["workers"] = workers
    if (out / ".samples").is_dir():
        r = chunk_rate(out / ".samples", workers)
        t_first = r.pop("t_first_completions", None)
        row.update(r)
        if t_first is not None and r.get("samples_per_s_steady"):
            # before the steady state: process start, Ray start, loading/compiling (one chunk each less)
            row["startup_s"] = t_first - t_start - workers * chunk / r["samples_per_s_steady"]
    cert = out / "certificate.json"
    if cert.is_file():
        c = json.loads(cert.read_text())
        row["certificate_peak_rss_mib"] = (c.get("resources") or {}).get("peak_rss_mib")
        row["n_failures"] = c.get("n_failures")
    row["samples_per_s_overall"] = n / m["wall_s"]
    drv = [v for v in (row["driver_peak_rss_mib_sampled"], row.get("certificate_peak_rss_mib")) if v]
    if executor == "local" and m["wait4_max_rss_mib"]:
        drv.append(m["wait4_max_rss_mib"])       # no descendants: the driver's exact peak
    row["peak_rss_mib_driver"] = max(drv) if drv else None
    row["peak_rss_mib_workers_max"] = max(m["ray_worker_peak_rss_mib"]) if m["ray_worker_peak_rss_mib"] else None
    shutil.rmtree(out, ignore_errors=True)
    return row


def sweep_point(members: int, work: Path, cache: Path, timeout_s: float) -> dict:
    """One ``qftjax sweep`` process over ``members`` variants (local executor)."""
    out = work / f"sweep_{members}"
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "experiments.cli", "sweep", *SWEEP_ARGS, "--vary", f"{SWEEP_KEY}=8:12:{members}",
           "--no-progress", "--out", str(out), "--compile-cache", str(cache)]
    m = _measure(cmd, _env(cache), timeout_s)
    row = {"members": members, **m, "peak_rss_mib": m["wait4_max_rss_mib"] or m["driver_peak_rss_mib_sampled"],
           "members_per_s": members / m["wall_s"]}
    js = out / "sweep.json"
    if js.is_file():
        row["sweep_json_bytes"] = js.stat().st_size
        row["n_rows"] = len(json.loads(js.read_text())["rows"])
    shutil.rmtree(out, ignore_errors=True)
    return row


def _ratio(rows, key, lo, hi):
    a = next((r.get(key) for r in rows if r["n"] == lo), None)
    b = next((r.get(key) for r in rows if r["n"] == hi), None)
    return b / a if a and b else None


def projection(n_total: int, chunk: int, local_rate: float, ray2_rate: float, startup_s: float,
               workers=WORKERS) -> dict:
    """Time of ``n_total`` samples on N workers from the measured rates (see the module docstring)."""
    per_worker = ray2_rate / 2
    n_chunks = math.ceil(n_total / chunk)
    rows = []
    for N in workers:
        rate = N * per_worker
        waves = math.ceil(n_chunks / N)
        rows.append({"workers": N, "samples_per_s": rate, "time_s": startup_s + n_total / rate,
                     "time_s_in_waves": startup_s + waves * chunk / per_worker, "waves": waves,
                     "time_h": (startup_s + waves * chunk / per_worker) / 3600})
    return {"n_samples": n_total, "chunk_size": chunk, "n_chunks": n_chunks, "local_samples_per_s": local_rate,
            "ray_2_workers_samples_per_s": ray2_rate, "ray_2_workers_over_local": ray2_rate / local_rate,
            "two_worker_efficiency": ray2_rate / (2 * local_rate),
            "per_worker_samples_per_s": per_worker, "startup_s": startup_s, "rows": rows,
            "assumption": "aggregate rate = N x (measured 2-worker Ray rate / 2): linear in N at the measured "
                          "2-worker rate; each worker one CPU as Ray schedules it; time = measured start-up "
                          "(process, Ray, compilation) + the chunks dealt in waves of N (time_s_in_waves, "
                          "time_h), or n / rate (time_s); no driver or object-store limit modelled (the driver "
                          "writes ~60 KB a chunk). two_worker_efficiency = 2-worker rate / (2 x local rate); "
                          "the local process already uses every core (XLA threads), so 0.5 means the 2 workers "
                          "match it on these 2 cores"}


def run(quick: bool = False) -> dict:
    from qftjax.stats import zero_failure_sample_size
    counts, chunk = (QUICK_COUNTS, QUICK_CHUNK) if quick else (COUNTS, CHUNK)
    members = QUICK_SWEEP_MEMBERS if quick else SWEEP_MEMBERS
    n_cert = zero_failure_sample_size(1e-4, 1e-6)
    timeout = 900 if quick else 3600
    res: dict = {"name": NAME, "quick": quick, "cpu_count": os.cpu_count(), "load_start": _load(),
                 "target": {"epsilon": 1e-4, "beta": 1e-6, "n_samples": n_cert},
                 "seed": SEED, "chunk_size": chunk}
    try:
        import ray  # noqa: F401
        executors: tuple = ("local", "ray")
    except ImportError:
        from qftjax.optional import install_command
        executors = ("local",)
        res["ray"] = f"not measured: ray is not installed ({install_command('ray')})"
    work = Path(tempfile.mkdtemp(prefix="certify_scaling_"))
    try:
        cache = work / "xla"
        short = work / "short.toml"
        short.write_text(config_text({**SHORTENED, "certify.chunk_size": chunk}))
        res["memory_config"] = {"base": "sims/configs/paper.toml", "dropped": ["design.tune"],
                                "shortened": SHORTENED, "requirements": "all four classes (the config's)",
                                "note": "flights shortened so that 1.4e4 samples take minutes; the frequency "
                                        "checks on 100 frequencies; every requirement class and column kept; "
                                        "outcomes not looked at (the hand design fails its frequency specs)"}
        # warm-up: fills the compilation cache every measured process then loads from
        res["warmup"] = certify_point(short, chunk, chunk, "local", work, cache, timeout)
        rows = []
        for ex in executors:
            for n in counts:
                r = certify_point(short, n, chunk, ex, work, cache, timeout)
                rows.append({"n": n, **r})
                print(f"certify_scaling: {ex} n={n}: driver {r['peak_rss_mib_driver']} MiB, workers "
                      f"{r['peak_rss_mib_workers_max']} MiB, {r.get('samples_per_s_steady')} samples/s",
                      file=sys.stderr, flush=True)
        res["memory_series"] = rows
        lo, hi = counts[0], counts[-1]
        ratios = {}
        for ex in executors:
            rr = [r for r in rows if r["executor"] == ex]
            ratios[ex] = {"driver": _ratio(rr, "peak_rss_mib_driver", lo, hi)}
            if ex == "ray":
                ratios[ex]["workers_max"] = _ratio(rr, "peak_rss_mib_workers_max", lo, hi)
        res["rss_ratio_largest_over_smallest"] = {"n": [lo, hi], **ratios}
        res["memory_flat"] = all(v is not None and v <= 1 + FLAT_TOL for d in ratios.values() for v in d.values())
        # throughput of the full paper certificate, a few chunks
        paper = work / "paper.toml"
        paper.write_text(config_text({"certify.chunk_size": chunk}))
        pc = chunk
        full: dict = {"config": "sims/configs/paper.toml without [design.tune] (its hand design), every class, "
                                "full missions", "chunk_size": pc}
        base = short if quick else paper
        full["measured_on"] = "the shortened config (quick mode)" if quick else "the full paper config"
        full["warmup"] = certify_point(base, pc, pc, "local", work, cache, timeout)
        full["local"] = certify_point(base, (2 if quick else 4) * pc, pc, "local", work, cache, timeout)
        if "ray" in executors:
            full["ray"] = certify_point(base, (4 if quick else 8) * pc, pc, "ray", work, cache, timeout)
        for ex in ("local", "ray"):
            if ex in full:
                print(f"certify_scaling: throughput {ex}: {full[ex].get('samples_per_s_steady')} samples/s",
                      file=sys.stderr, flush=True)
        res["throughput"] = full
        lr = full["local"].get("samples_per_s_steady")
        rr_ = full.get("ray", {}).get("samples_per_s_steady")
        if lr and rr_:
            startup = full["ray"].get("startup_s") or 0.0
            res["projection"] = projection(n_cert, pc, lr, rr_, max(0.0, startup))
            res["projection"]["based_on"] = full["measured_on"]
            ls = max(0.0, full["local"].get("startup_s") or 0.0)
            res["projection"]["local_executor"] = {
                "time_s": ls + n_cert / lr, "time_h": (ls + n_cert / lr) / 3600, "startup_s": ls,
                "note": "one local process (XLA's threads on every core of this machine), for comparison"}
        # qftjax sweep: memory against the family size
        sw: dict = {"command": ["qftjax", "sweep", *SWEEP_ARGS, "--vary", f"{SWEEP_KEY}=8:12:<members>",
                                "--no-progress"],
                    "warmup": sweep_point(members[0], work, cache, timeout), "rows": []}
        for m in members:
            sw["rows"].append(sweep_point(m, work, cache, timeout))
            print(f"certify_scaling: sweep {m} members: {sw['rows'][-1]['peak_rss_mib']} MiB, "
                  f"{sw['rows'][-1]['wall_s']:.0f} s", file=sys.stderr, flush=True)
        a, b = sw["rows"][0].get("peak_rss_mib"), sw["rows"][-1].get("peak_rss_mib")
        sw["rss_ratio_largest_over_smallest"] = b / a if a and b else None
        sw["memory_flat"] = bool(sw["rss_ratio_largest_over_smallest"] and
                                 sw["rss_ratio_largest_over_smallest"] <= 1 + FLAT_TOL)
        res["sweep"] = sw
    finally:
        shutil.rmtree(work, ignore_errors=True)
    res["load_end"] = _load()
    res["summary"] = _summary(res)
    return res


def _summary(res: dict) -> str:
    parts = []
    rat = res.get("rss_ratio_largest_over_smallest", {})
    for ex in ("local", "ray"):
        if ex in rat:
            d = rat[ex]
            parts.append(f"{ex} peak RSS x{d['driver']:.3f}" + (f" (workers x{d['workers_max']:.3f})"
                                                                if d.get("workers_max") else "")
                         if d.get("driver") else f"{ex}: no ratio")
    p = res.get("projection")
    if p:
        r = {row["workers"]: row for row in p["rows"]}
        parts.append(f"{p['n_samples']} samples: {r[1]['time_h']:.1f} h on 1 worker, "
                     f"{r[max(r)]['time_h']:.2f} h on {max(r)}")
    if "sweep" in res and res["sweep"].get("rss_ratio_largest_over_smallest"):
        parts.append(f"sweep peak RSS x{res['sweep']['rss_ratio_largest_over_smallest']:.3f}")
    n = res.get("rss_ratio_largest_over_smallest", {}).get("n")
    return (f"n {n[0]} -> {n[1]}: " if n else "") + "; ".join(parts)


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv), indent=1, default=float))
