"""``qftjax tune --resume``: a run interrupted (SIGTERM) after its first checkpoint and resumed
ends at the same θ, bit for bit, as an uninterrupted run with the same seeds (tiny problem)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

TUNING = {"steps": 3, "train_plants": 1, "train_wind": 1, "train_duration_s": 0.5,
          "train_scenarios": ["square", "disturbance_hover"], "validation_every": 2,
          "checkpoint_every": 1, "validation_plants": 1, "validation_wind": 1, "test_plants": 1,
          "test_wind": 1, "qft_start": "config", "n_sobol": 0}


def _config(tmp: Path) -> Path:
    from _configs import config_text
    p = tmp / "tiny.toml"
    p.write_text(config_text("paper", {"scenarios.square.side_m": 1.0,
                                       **{f"tuning.{k}": v for k, v in TUNING.items()}}))
    return p


def _cmd(cfg, out, cache, *extra):
    return [sys.executable, "-m", "experiments.cli", "tune", "--config", str(cfg), "--out", str(out),
            "--no-progress", "--compile-cache", str(cache), *extra]


def _theta(out: Path):
    from optimize.joint.train import load_checkpoint
    return load_checkpoint(out / "checkpoint.pkl", config_hash=None)   # a checked record (qftjax.integrity)


@pytest.mark.slow
def test_resume_after_interrupt_matches_uninterrupted(tmp_path):
    cfg, cache = _config(tmp_path), tmp_path / "cache"
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    a, b = tmp_path / "a", tmp_path / "b"
    # the uninterrupted run (a) and the one to interrupt (b) start together: two processes
    # compiling on two cores. The test hook holds b after its first joint-tuning checkpoint, so
    # the signal lands there (qftjax.testhooks).
    a_err = (tmp_path / "a.stderr").open("w+")
    pa = subprocess.Popen(_cmd(cfg, a, cache), env=env, stdout=subprocess.DEVNULL, stderr=a_err)
    paused = dict(env, QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT="60:joint")
    p = subprocess.Popen(_cmd(cfg, b, cache), env=paused, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    while not (b / "checkpoint.pkl").is_file():
        assert p.poll() is None, "run ended before its first checkpoint: " + p.stderr.read().decode()[-2000:]
        assert time.time() - t0 < 3000, "no checkpoint within 3000 s"
        time.sleep(0.2)
    first = _theta(b)["step"]
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=600) == 143
    pa.wait(timeout=3000)
    a_err.seek(0)
    assert (a / "tuning.json").is_file(), a_err.read()[-3000:]
    st = _theta(b)
    assert st["step"] == first < 3 and not (b / "tuning.json").exists()
    r = subprocess.run(_cmd(cfg, b, cache, "--resume"), env=env, capture_output=True, text=True, timeout=3000)
    assert (b / "tuning.json").is_file(), r.stderr[-3000:]
    sa, sb = _theta(a), _theta(b)
    for x, y in zip(jax.tree_util.tree_leaves(sa["theta"]), jax.tree_util.tree_leaves(sb["theta"])):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(jax.tree_util.tree_leaves(sa["opt_state"]), jax.tree_util.tree_leaves(sb["opt_state"])):
        np.testing.assert_array_equal(x, y)
    assert [h["loss"] for h in sa["history"]] == [h["loss"] for h in sb["history"]]
    assert [v["loss"] for v in sa["validation"]] == [v["loss"] for v in sb["validation"]]
