"""Same config and seed → bit-identical JSON results whatever the number of workers or the chunk
size; every output records its provenance (config hash, seeds, versions, git revision, platform)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from experiments.output import provenance
from qftjax.config import shipped_config_text
from sims.study import STUDY_PRESETS, load_study


def test_provenance_records_everything():
    st = load_study("paper")
    p = provenance(st, seed=None)
    assert p["config_sha256"] == st.sha256 and len(p["config_sha256"]) == 64
    assert p["seeds"]["template.seed"] == st.problem.template.seed
    assert p["seeds"]["verification.seed"] == st.problem.verification.seed
    assert {f"scenarios.{n}.seed" for n, _ in st.scenarios} <= set(p["seeds"])
    assert set(p["versions"]) == {"qftjax", "jax", "jaxlib", "numpy", "scipy", "optax"}
    assert p["versions"]["numpy"] and p["versions"]["jax"]
    assert p["git"]["revision"] == "unknown" or len(p["git"]["revision"]) == 40
    assert {"python", "system", "machine", "jax_backend", "jax_x64"} <= set(p["platform"])
    assert provenance(st) == provenance(st)                   # no clock time inside
    assert provenance(st, **{"--seed": 5})["seeds"]["--seed"] == 5


def test_provenance_of_a_qft_problem():
    from qftjax.config import load_config
    cfg = load_config("textbook_integrator")
    p = provenance(cfg)
    assert p["config_sha256"] == cfg.sha256 and p["seeds"]["design.tune.seed"] == 0


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if "wall_time" not in k}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


@pytest.mark.slow
def test_simulate_bit_identical_across_workers_and_chunks(tmp_path):
    text = shipped_config_text("paper", STUDY_PRESETS)
    assert "chunk_size = 4096" in text
    results = []
    for workers, chunk in ((1, 4096), (2, 2)):
        f = tmp_path / f"w{workers}.toml"
        body = text.replace("chunk_size = 4096", f"chunk_size = {chunk}\nworkers = {workers}")
        f.write_text(body.replace("duration_s = 20.0", "duration_s = 2.0"))
        out = tmp_path / f"out{workers}"
        r = subprocess.run([sys.executable, "-m", "experiments.cli", "simulate", "--config", str(f),
                            "--scenario", "hover", "--n-plants", "3", "--n-wind", "1", "--out", str(out)],
                           capture_output=True, text=True, timeout=900, env={**os.environ, "JAX_PLATFORMS": "cpu"})
        assert r.returncode == 0, r.stderr[-2000:]
        s = json.loads((out / "summary.json").read_text())
        s["run"].pop("config_source"), s["run"].pop("config_sha256")
        s["provenance"].pop("config_source"), s["provenance"].pop("config_sha256")
        results.append(_strip(s))
    assert results[0] == results[1]
