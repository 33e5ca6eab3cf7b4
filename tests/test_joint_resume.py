"""``qftjax tune --resume``: a run interrupted (SIGTERM) after its first checkpoint and resumed
ends at the same θ, bit for bit, as an uninterrupted run with the same seeds (tiny problem)."""
from __future__ import annotations

import os
import pickle
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

TUNING = """
[tuning]
steps = 3
train_plants = 1
train_wind = 1
train_duration_s = 0.5
train_scenarios = ["square", "disturbance_hover"]
validation_every = 2
checkpoint_every = 1
validation_plants = 1
validation_wind = 1
test_plants = 1
test_wind = 1
qft_start = "config"
n_sobol = 0
"""


def _config(tmp: Path) -> Path:
    text = (Path(__file__).parents[1] / "sims" / "configs" / "paper.toml").read_text()
    text = re.sub(r"(?m)^side_m = 20\.0.*$", "side_m = 1.0", text)
    p = tmp / "tiny.toml"
    p.write_text(text + TUNING)
    return p


def _cmd(cfg, out, cache, *extra):
    return [sys.executable, "-m", "experiments.cli", "tune", "--config", str(cfg), "--out", str(out),
            "--no-progress", "--compile-cache", str(cache), *extra]


def _theta(out: Path):
    with open(out / "checkpoint.pkl", "rb") as fh:
        st = pickle.load(fh)
    return st


@pytest.mark.slow
def test_resume_after_interrupt_matches_uninterrupted(tmp_path):
    cfg, cache = _config(tmp_path), tmp_path / "cache"
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    a = tmp_path / "a"
    r = subprocess.run(_cmd(cfg, a, cache), env=env, capture_output=True, text=True, timeout=3000)
    assert (a / "tuning.json").is_file(), r.stderr[-3000:]
    b = tmp_path / "b"
    p = subprocess.Popen(_cmd(cfg, b, cache), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    while time.time() - t0 < 3000:
        if (b / "checkpoint.pkl").is_file() and _theta(b)["step"] >= 1:
            break
        assert p.poll() is None, "run ended before its first checkpoint"
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    p.wait(timeout=600)
    st = _theta(b)
    assert st["step"] < 3 and not (b / "tuning.json").exists()
    r = subprocess.run(_cmd(cfg, b, cache, "--resume"), env=env, capture_output=True, text=True, timeout=3000)
    assert (b / "tuning.json").is_file(), r.stderr[-3000:]
    sa, sb = _theta(a), _theta(b)
    for x, y in zip(jax.tree_util.tree_leaves(sa["theta"]), jax.tree_util.tree_leaves(sb["theta"])):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(jax.tree_util.tree_leaves(sa["opt_state"]), jax.tree_util.tree_leaves(sb["opt_state"])):
        np.testing.assert_array_equal(x, y)
    assert [h["loss"] for h in sa["history"]] == [h["loss"] for h in sb["history"]]
    assert [v["loss"] for v in sa["validation"]] == [v["loss"] for v in sb["validation"]]
