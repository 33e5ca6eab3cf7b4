"""Certificate throughput: samples per second for the full requirement set (frequency, steps,
hanging mass, square mission) on the local executor and on a local Ray cluster with 2 workers,
in the same run, on the same samples (results must be identical), plus peak memory per chunk."""
from __future__ import annotations

import os
import resource
import tempfile
import time
from dataclasses import replace

import numpy as np

NAME = "certify_throughput"


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(quick: bool = False) -> dict:
    from sims.montecarlo.certify import run_certificate
    from sims.montecarlo.store import ChunkStore
    from sims.study import load_study
    st = load_study("paper")
    chunk = 8 if quick else 64
    n = 2 * chunk if quick else 4 * chunk
    st = replace(st, certify=replace(st.certify, chunk_size=chunk))
    seed = 90210
    out = {"n_samples": n, "chunk_size": chunk, "requirements": list(st.certify.requirements),
           "design": "the config's [design] controller and prefilter (hand design)", "cpu_count": os.cpu_count()}
    with tempfile.TemporaryDirectory() as d:
        # warm-up chunk (compilation), then the timed local run on fresh chunks
        t0 = time.perf_counter()
        run_certificate(st, chunk, seed, ChunkStore(f"{d}/warm", "w"))
        out["local_first_chunk_s_incl_compile"] = time.perf_counter() - t0
        rss0 = _rss_mb()
        t0 = time.perf_counter()
        loc = run_certificate(st, n, seed, ChunkStore(f"{d}/local", "l"))
        tl = time.perf_counter() - t0
        out["local_s"] = tl
        out["local_samples_per_s_warm"] = n / tl
        out["process_peak_rss_mb"] = _rss_mb()
        out["peak_rss_growth_during_local_run_mb"] = _rss_mb() - rss0
        try:
            import ray
        except ImportError:
            from qftjax.optional import install_command
            out["ray"] = f"not measured: ray is not installed ({install_command('ray')})"
            return out
        t0 = time.perf_counter()
        try:
            rr = run_certificate(st, n, seed, ChunkStore(f"{d}/ray", "r"), executor="ray", num_cpus=2)
        finally:
            ray.shutdown()
        tr = time.perf_counter() - t0
        out["ray_2_workers_s_incl_worker_compile"] = tr
        out["ray_samples_per_s"] = n / tr
        out["ray_over_local_speed"] = tl / tr
        out["identical_results"] = bool(all(np.array_equal(loc[k], rr[k]) for k in loc))
        out["note"] = ("each Ray worker is a fresh process that compiles the rollouts itself, so on one "
                       "2-core machine Ray pays the compile twice and shares the same cores; it pays off "
                       "on a cluster, where the local executor cannot follow")
    return out
