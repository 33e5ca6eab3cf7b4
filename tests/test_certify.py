"""Monte Carlo certificate: fresh-seed refusal, identical results whatever the chunk size and
executor, resume from written chunks, the CLI's certificate.json."""
import json
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from _plots import assert_png_drawn, png_stats
from qftjax.errors import QFTInputError
from sims.montecarlo.certify import certify_seeds, check_fresh_seed, run_certificate
from sims.montecarlo.store import ChunkStore
from sims.study import load_study


def _study(requirements, chunk):
    st = load_study("paper")
    return replace(st, certify=replace(st.certify, requirements=tuple(requirements), chunk_size=chunk))


def test_seed_overlapping_design_is_refused():
    st = load_study("paper")
    used = certify_seeds(st)
    assert used["verification.seed"] == st.problem.verification.seed
    with pytest.raises(QFTInputError, match="verification.seed"):
        check_fresh_seed(st.problem.verification.seed, used)
    check_fresh_seed(987654, used)


def test_shipped_certificate_seed_is_fresh_and_development_seeds_are_refused(tmp_path):
    """The shipped seed is none of the recorded development seeds, and a file whose certificate
    seed is one of them is refused when it is loaded (the error names the list)."""
    from _configs import config_text
    st = load_study("paper")
    assert 7001 in st.certify.development_seeds       # the seed whose outcomes moved the W_i corner
    assert st.certify.seed not in st.certify.development_seeds
    check_fresh_seed(st.certify.seed, certify_seeds(st))
    for seed in st.certify.development_seeds:
        f = tmp_path / f"s{seed}.toml"
        f.write_text(config_text("paper", {"certify.seed": seed}))
        with pytest.raises(QFTInputError, match="certify.seed") as e:
            load_study(str(f))
        assert "certify.development_seeds" in str(e.value) or seed in (0, 1)   # 0, 1 also design seeds
    f = tmp_path / "bad_list.toml"
    f.write_text(config_text("paper", {"certify.development_seeds": [3, "x"]}))
    with pytest.raises(QFTInputError, match=r"certify.development_seeds\[1\]"):
        load_study(str(f))


@pytest.mark.slow
def test_frequency_requirements_independent_of_chunking_and_executor(tmp_path):
    a = run_certificate(_study(["frequency"], 7), 20, 4242, ChunkStore(tmp_path / "a", "h"))
    b = run_certificate(_study(["frequency"], 3), 20, 4242, ChunkStore(tmp_path / "b", "h"))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_resume_continues_from_chunks(tmp_path):
    st = _study(["frequency"], 5)
    store = ChunkStore(tmp_path / "s", "h")
    full = run_certificate(st, 12, 99, ChunkStore(tmp_path / "full", "h"))
    store.write(0, 5, {k: v[:5] for k, v in full.items()})    # as if killed after one chunk
    calls = []
    got = run_certificate(st, 12, 99, store, progress=lambda d, n, f: calls.append(d))
    assert calls[0] == 5 and calls[-1] == 12
    for k in full:
        np.testing.assert_array_equal(full[k], got[k])


@pytest.mark.slow          # 130 s; the Ray chunk store is also checked in test_mc_store.py
def test_ray_executor_equals_local(tmp_path):
    pytest.importorskip("ray")
    import ray
    st = _study(["frequency"], 4)
    loc = run_certificate(st, 10, 31, ChunkStore(tmp_path / "l", "h"))
    try:
        ray_ = run_certificate(st, 10, 31, ChunkStore(tmp_path / "r", "h"), executor="ray", num_cpus=2)
    finally:
        ray.shutdown()
    for k in loc:
        np.testing.assert_array_equal(loc[k], ray_[k], err_msg=k)


@pytest.mark.slow
def test_time_domain_independent_of_chunking(tmp_path):
    a = run_certificate(_study(["hanging_mass"], 4), 6, 555, ChunkStore(tmp_path / "a", "h"))
    b = run_certificate(_study(["hanging_mass"], 6), 6, 555, ChunkStore(tmp_path / "b", "h"))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert np.all(np.isfinite(a["hanging_peak_deg"])) and np.all(a["hanging_peak_deg"] > 1.0)
    # the worst-case plots re-simulate samples exactly as the run did
    from sims.montecarlo.certify import hanging_mass_histories
    st = _study(["hanging_mass"], 4)
    h = hanging_mass_histories(st, 6, 555, [1, 4])
    after = h["t"] >= h["onset_s"]
    np.testing.assert_allclose(np.abs(h["error_deg"][:, after]).max(axis=1), a["hanging_peak_deg"][[1, 4]], rtol=1e-5)


def test_cli_certificate(tmp_path):
    from _configs import config_text
    cfg = tmp_path / "c.toml"       # certify the hand design (no tuning), frequency checks only
    cfg.write_text(config_text("paper", {"certify.n_samples": 30, "certify.requirements": ["frequency"],
                                         "certify.chunk_size": 16}, drop=("design.tune",)))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "qftjax", "certify", "--config", str(cfg), "--out", str(out),
                        "--no-progress", "--no-worst-case"], capture_output=True, text=True)
    assert r.returncode in (0, 1), r.stderr[-2000:]
    c = json.loads((out / "certificate.json").read_text())
    for k in ("n_samples", "n_failures", "epsilon", "beta", "violation_upper_bound", "certified",
              "failures_per_requirement", "seeds", "design_hash", "wall_time_s"):
        assert k in c
    assert c["n_samples"] == 30
    st = load_study("paper")
    assert c["seeds"]["certify"] == st.certify.seed
    assert set(st.certify.development_seeds) <= set(c["seeds"]["excluded_seeds"])
    assert c["seeds"]["certify"] not in c["seeds"]["excluded_seeds"]
    assert c["certified"] == (c["violation_upper_bound"] <= c["epsilon"])
    assert c["n_failures"] >= max(c["failures_per_requirement"].values())
    # the plots, read back: drawn, with the red threshold lines on the histograms, and red points
    # in the scatter exactly when samples failed (the rest is grey)
    assert_png_drawn(out / "report" / "histograms.png")
    assert_png_drawn(out / "report" / "failures_scatter.png", min_coloured_fraction=0.0)
    assert (png_stats(out / "report" / "failures_scatter.png")["coloured_fraction"] > 0) == (c["n_failures"] > 0)
    bad = subprocess.run([sys.executable, "-m", "qftjax", "certify", "--config", str(cfg), "--out",
                          str(tmp_path / "o2"), "--seed", "1", "--no-progress"], capture_output=True, text=True)
    assert bad.returncode == 2 and "certify.seed" in bad.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "o2" / "certificate.json").exists()


@pytest.mark.slow
def test_chunk_sharded_across_devices_gives_same_results(tmp_path):
    """Two forced host devices (XLA flag) shard each chunk; results equal the one-device run."""
    code = ("import os, sys, numpy as np, qftjax; qftjax.enable_x64()\n"
            "from dataclasses import replace\n"
            "from sims.study import load_study\nfrom sims.montecarlo.certify import run_certificate\n"
            "from sims.montecarlo.store import ChunkStore\nimport jax\n"
            "st = load_study('paper'); st = replace(st, certify=replace(st.certify, requirements=('hanging_mass',), chunk_size=4))\n"
            "c = run_certificate(st, 4, 555, ChunkStore(sys.argv[1], 'h'))\n"
            "np.save(sys.argv[2], c['hanging_peak_deg']); print(jax.local_device_count())\n")
    outs = []
    for ndev in (1, 2):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={ndev}", JAX_PLATFORMS="cpu")
        f = tmp_path / f"peak{ndev}.npy"
        r = subprocess.run([sys.executable, "-c", code, str(tmp_path / f"s{ndev}"), str(f)], env=env,
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-2000:]
        assert r.stdout.strip().splitlines()[-1] == str(ndev)
        outs.append(np.load(f))
    np.testing.assert_array_equal(outs[0], outs[1])
