"""Benchmark certify_scaling and the streaming it measures: the store read chunk by chunk, the
certificate's figures reduced from it (equal to those of the whole columns), draws fixed by the
sample index whatever the sample count, the sweep's streamed sweep.json, the process-tree memory
sampler, the projection, and (slow) the quick run through ``qftjax bench``."""
import json
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest


def _cols(a, b, rng):
    n = b - a
    v = rng.standard_normal(n)
    v[rng.random(n) < 0.1] = np.nan
    return {"sample": np.arange(a, b), "param_mass": rng.uniform(1.4, 1.6, n), "param_arm": np.full(n, 0.25),
            "wind_speed_m_s": rng.uniform(2, 5, n).astype(np.float32),
            "hanging_peak_deg": rng.uniform(5, 25, n).astype(np.float32), "metric": v,
            "hanging_peak_ok": rng.random(n) < 0.9, "hanging_recovery_ok": rng.random(n) < 0.95,
            "hanging_status_ok": np.ones(n, bool), "passed": rng.random(n) < 0.8}


@pytest.fixture
def store(tmp_path):
    from sims.montecarlo.store import ChunkStore
    st = ChunkStore(tmp_path / "s", "h")
    rng = np.random.default_rng(3)
    for a, b in ((0, 7), (7, 20), (20, 21), (21, 40)):
        st.write(a, b, _cols(a, b, rng))
    return st


def test_iter_chunks_is_read_cut_at_the_chunks(store):
    from sims.montecarlo.store import IncompleteStore
    whole = store.read(40)
    parts = list(store.iter_chunks(40))
    assert [(a, b) for a, b, _ in parts] == [(0, 7), (7, 20), (20, 21), (21, 40)]
    for k in whole:
        np.testing.assert_array_equal(np.concatenate([c[k] for _, _, c in parts]), whole[k])
    cut = list(store.iter_chunks(30, columns=["passed"]))
    assert cut[-1][:2] == (21, 30) and set(cut[-1][2]) == {"passed"} and len(cut[-1][2]["passed"]) == 9
    with pytest.raises(IncompleteStore):
        list(store.iter_chunks(41))
    (store.root / "chunk_000000007_000000020.parquet").unlink()
    with pytest.raises(IncompleteStore):
        list(store.iter_chunks(40))


def test_reduction_equals_the_whole_columns(store):
    from sims.montecarlo.reduce import Histogram, Thinned, reduce_samples
    whole = store.read(40)
    red = reduce_samples(store, 40, ["hanging_mass"])
    assert red.n == 40 and red.n_failures == int(np.sum(~whole["passed"]))
    assert red.failures == {k: int(np.sum(~whole[k])) for k in ("hanging_peak_ok", "hanging_recovery_ok",
                                                                 "hanging_status_ok")}
    for k in ("metric", "hanging_peak_deg", "wind_speed_m_s"):
        v = np.asarray(whole[k], float)
        fin = v[np.isfinite(v)]
        s = red.summary()[k]
        assert s["min"] == fin.min() and s["max"] == fin.max() and s["n_nonfinite"] == v.size - fin.size
        assert s["mean"] == pytest.approx(fin.mean(), rel=1e-12)
        h = Histogram(red.stats[k].edges(40))
        for _, _, c in store.iter_chunks(40):
            h.add(c[k])
        counts, edges = np.histogram(fin, bins=40)
        np.testing.assert_array_equal(h.edges, edges)
        np.testing.assert_array_equal(h.counts, counts)
    assert "param_mass" not in red.summary()
    assert red.stats["param_arm"].hi - red.stats["param_arm"].lo == 0     # no spread: not in the scatter
    worst = np.argsort(-np.asarray(whole["hanging_peak_deg"], float), kind="stable")[:3]
    assert [i for i, _ in red.top] == whole["sample"][worst].tolist()
    # thinning: every row when they fit, else every k-th of the selection
    for limit, stride in ((100, 1), (10, 4)):
        t = Thinned(40, limit, ["param_mass"])
        for _, _, c in store.iter_chunks(40):
            t.add(c, np.ones(len(c["passed"]), bool))
        assert t.stride == stride
        np.testing.assert_array_equal(t.column("param_mass"), whole["param_mass"][::stride])


def test_draws_fixed_by_the_sample_index_whatever_the_count():
    """Sample i's vehicle and wind are those of block i // DRAW_BLOCK: the same in a run of any
    size and in any chunk (here across a block boundary)."""
    import qftjax
    qftjax.enable_x64()
    import jax

    from sims.montecarlo.certify import DRAW_BLOCK, _draws, _task
    from sims.study import load_study
    st = load_study("paper")
    idx = np.arange(DRAW_BLOCK - 3, DRAW_BLOCK + 2)
    small, big = _task(st, DRAW_BLOCK + 2, 5), _task(st, 10 * DRAW_BLOCK, 5)
    v1, w1, _ = _draws(small, idx)
    v2, w2, _ = _draws(big, idx)
    parts = [_draws(big, idx[:2]), _draws(big, idx[2:])]
    for k in v1:
        np.testing.assert_array_equal(v1[k], v2[k])
        np.testing.assert_array_equal(np.concatenate([p[0][k] for p in parts]), v1[k])
    for a, b in zip(jax.tree_util.tree_leaves(w1), jax.tree_util.tree_leaves(w2)):
        np.testing.assert_array_equal(a, b)
    assert len(np.unique(v1["mass"])) == idx.size           # fresh draws, not repeated rows
    assert not np.array_equal(_draws(_task(st, 10, 6), np.arange(3))[0]["mass"], v1["mass"][:3])


def test_streamed_sweep_json_is_write_json_text(tmp_path):
    """sweep.json's variants written one at a time give write_json's text exactly."""
    import experiments.commands.sweep as S
    from experiments.output import write_json
    details = [{"variant": {"k": 1.0}, "result": {"a": np.arange(3), "b": float("nan"), "c": [[1, 2], {"x": "y\nz"}],
                                                  "e": {}, "f": []}}, {"variant": {}, "result": None}, 3.5]
    data = {"config": "c", "vary": [{"key": "k", "values": [1.0, 2.0]}], "mode": {"a": 1},
            "rows": [{"x": np.float64(1.0), "y": None}], "variants": S._VARIANTS, "wall_time_s": 1.0,
            "note": "n", "provenance": {"p": [1]}}
    S._write_sweep_json(tmp_path / "a.json", data, iter(details))
    write_json(tmp_path / "b.json", {**data, "variants": details})
    assert (tmp_path / "a.json").read_text() == (tmp_path / "b.json").read_text()
    assert json.loads((tmp_path / "a.json").read_text())["variants"][2] == 3.5


def test_tree_sampler_sees_a_child_peak():
    from experiments.benchmarks.certify_scaling import _measure
    code = "import time; x = bytearray(80 * 2**20); x[::4096] = b'1' * len(x[::4096]); time.sleep(1.0)"
    m = _measure([sys.executable, "-c", code], dict(os.environ), 60)
    assert m["exit_code"] == 0 and m["sampler_error"] is None
    assert m["driver_peak_rss_mib_sampled"] > 75 and m["wait4_max_rss_mib"] > 75


def test_tree_sampler_follows_descendants_and_tells_ray_workers():
    from experiments.benchmarks.certify_scaling import _is_ray_worker, _measure
    code = ("import subprocess, sys; subprocess.run([sys.executable, '-c', "
            "\"import time; x = bytearray(60 * 2**20); x[::4096] = b'1' * len(x[::4096]); time.sleep(1.5)\"])")
    m = _measure([sys.executable, "-c", code], dict(os.environ), 60)
    assert m["exit_code"] == 0 and m["other_descendants_peak_rss_mib"] > 55 and m["ray_worker_peak_rss_mib"] == []
    assert _is_ray_worker("ray::_call") and _is_ray_worker("ray::IDLE")
    assert _is_ray_worker("/venv/bin/python /venv/lib/ray/_private/workers/default_worker.py --node-ip-address=x")
    assert not _is_ray_worker("ray::DashboardAgent") and not _is_ray_worker("ray::RuntimeEnvAgent")
    assert not _is_ray_worker("/venv/lib/ray/core/src/ray/raylet/raylet --raylet_socket_name=x "
                              "--python_worker_command=/venv/bin/python setup_worker.py default_worker.py")


def test_chunk_rate_from_write_times(tmp_path):
    from experiments.benchmarks.certify_scaling import chunk_rate
    t0 = time.time()
    for i, t in enumerate((10.0, 11.0, 13.0, 15.0)):      # 10 samples a chunk; the first includes start-up
        p = tmp_path / f"chunk_{10 * i:09d}_{10 * i + 10:09d}.parquet"
        p.write_bytes(b"x")
        os.utime(p, (t0 + t, t0 + t))
    r = chunk_rate(tmp_path, 1)
    assert r["n_chunks"] == 4 and r["steady_samples"] == 30 and r["samples_per_s_steady"] == pytest.approx(6.0)
    r2 = chunk_rate(tmp_path, 2)
    assert r2["steady_samples"] == 20 and r2["samples_per_s_steady"] == pytest.approx(5.0)
    for i, t in enumerate((16.0, 17.0, 19.0, 21.0), start=4):   # 8 chunks, 2 workers: from the 4th completion
        p = tmp_path / f"chunk_{10 * i:09d}_{10 * i + 10:09d}.parquet"
        p.write_bytes(b"x")
        os.utime(p, (t0 + t, t0 + t))
    r3 = chunk_rate(tmp_path, 2)
    assert r3["steady_from_completion"] == 4 and r3["steady_samples"] == 40
    assert r3["samples_per_s_steady"] == pytest.approx(40 / 6.0)


def test_projection_from_the_rates():
    from experiments.benchmarks.certify_scaling import projection
    p = projection(138149, 128, local_rate=5.0, ray2_rate=8.0, startup_s=60.0)
    assert p["two_worker_efficiency"] == pytest.approx(0.8) and p["per_worker_samples_per_s"] == 4.0
    assert p["n_chunks"] == 1080
    for r in p["rows"]:
        assert r["samples_per_s"] == pytest.approx(4.0 * r["workers"])
        assert r["time_s"] == pytest.approx(60.0 + 138149 / r["samples_per_s"])
        assert r["waves"] == math.ceil(1080 / r["workers"])
        assert r["time_s_in_waves"] == pytest.approx(60.0 + r["waves"] * 128 / 4.0)
        assert r["time_s_in_waves"] >= r["time_s"] - 1e-9


def test_shortened_config_loads_and_is_shorter(tmp_path):
    from experiments.benchmarks.certify_scaling import SHORTENED, config_text
    from sims.scenarios import scenario_cases
    from sims.study import load_study
    short, full = tmp_path / "s.toml", tmp_path / "f.toml"
    short.write_text(config_text(SHORTENED))
    full.write_text(config_text())
    s, f = load_study(str(short)), load_study(str(full))
    assert s.problem.tune is None and s.certify.requirements == f.certify.requirements
    for name in ("step", "disturbance", "square"):
        ds = sum(c.duration_s for c in scenario_cases(name, s.scenario(name)))
        df = sum(c.duration_s for c in scenario_cases(name, f.scenario(name)))
        assert ds < df / 2, name


@pytest.mark.slow
def test_bench_quick(tmp_path):
    pytest.importorskip("ray")
    r = subprocess.run([sys.executable, "-m", "experiments.cli", "bench", "--only", "certify_scaling", "--quick",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=2400)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((tmp_path / "certify_scaling.json").read_text())
    from experiments.benchmarks.certify_scaling import QUICK_COUNTS, QUICK_SWEEP_MEMBERS
    from qftjax.stats import zero_failure_sample_size
    rows = res["memory_series"]
    assert [(x["executor"], x["n"]) for x in rows] == [(e, n) for e in ("local", "ray") for n in QUICK_COUNTS]
    for x in rows:
        assert x["exit_code"] in (0, 1), x["stderr_tail"]
        assert x["sampler_error"] is None
        assert x["peak_rss_mib_driver"] > 100 and x["samples_per_s_overall"] > 0
        if x["executor"] == "ray":
            assert x["peak_rss_mib_workers_max"] > 100 and all(n.startswith("ray::") or "default_worker" in n
                                                               for n in x["ray_worker_names"])
    rat = res["rss_ratio_largest_over_smallest"]
    assert rat["local"]["driver"] > 0 and rat["ray"]["driver"] > 0 and rat["ray"]["workers_max"] > 0
    # the projection is built from the measured rates
    p, th = res["projection"], res["throughput"]
    n = zero_failure_sample_size(1e-4, 1e-6)
    assert p["n_samples"] == n == res["target"]["n_samples"]
    assert p["local_samples_per_s"] == th["local"]["samples_per_s_steady"]
    assert p["ray_2_workers_samples_per_s"] == th["ray"]["samples_per_s_steady"]
    assert [x["workers"] for x in p["rows"]] == [1, 2, 8, 32, 128]
    for x in p["rows"]:
        assert x["samples_per_s"] == pytest.approx(x["workers"] * th["ray"]["samples_per_s_steady"] / 2)
        assert x["time_s"] == pytest.approx(p["startup_s"] + n / x["samples_per_s"])
    sw = res["sweep"]["rows"]
    assert [x["members"] for x in sw] == list(QUICK_SWEEP_MEMBERS)
    assert all(x["exit_code"] == 0 and x["peak_rss_mib"] > 100 and x["n_rows"] == x["members"] for x in sw)
