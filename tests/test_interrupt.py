"""Ctrl-C / SIGTERM: the command stops cleanly (exit 130 / 143, one last line on stderr), leaves
no directory that looks complete, keeps its checkpoint, and a re-run resumes to the same result.

The kill-and-resume tests start the command with the test hook
``QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT`` (:mod:`qftjax.testhooks`): it pauses right after its first
checkpoint, so the signal always arrives there and the command cannot finish first."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from _procs import wait_for

ENV = {**os.environ, "JAX_PLATFORMS": "cpu"}
PAUSED = {**ENV, "QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT": "60"}     # test hook, see the module docstring


def _start(argv, cwd, env=ENV):
    return subprocess.Popen([sys.executable, "-m", "experiments.cli", *argv], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _sigterm_at_first_checkpoint(argv, cwd, checkpointed, timeout_s: float = 600) -> tuple[int, str]:
    """Run the command paused after its first checkpoint (the test hook), wait until
    ``checkpointed()``, send SIGTERM there: (exit status, stderr)."""
    p = _start(argv, cwd, env=PAUSED)
    wait_for(lambda: checkpointed() or p.poll() is not None, timeout_s)
    if p.poll() is not None or not checkpointed():
        p.kill()
        _, err = p.communicate()
        pytest.fail(f"no checkpoint before the command ended or {timeout_s} s passed (exit {p.returncode}):\n"
                    + err[-2000:])
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=600)
    return p.returncode, err


def test_sigterm_handler_raises_keyboard_interrupt():
    from experiments.cli import _Stop, interrupt_signals
    with interrupt_signals():
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1.0)
        assert _Stop.signum == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None) or callable(signal.getsignal(signal.SIGTERM))


def test_atomic_output_dir_leaves_nothing_on_interrupt(tmp_path):
    from experiments.output import atomic_output_dir, write_json
    out = tmp_path / "new_parent" / "result"
    with pytest.raises(KeyboardInterrupt):
        with atomic_output_dir(out) as tmp:
            write_json(tmp / "partial.json", {"x": 1})
            raise KeyboardInterrupt
    assert not out.exists() and not (tmp_path / "new_parent").exists()
    with atomic_output_dir(out) as tmp:
        write_json(tmp / "done.json", {"x": 1})
    assert json.loads((out / "done.json").read_text()) == {"x": 1}
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_replacing_an_output_is_not_blocked_by_a_killed_process_backup(tmp_path):
    """A backup ``.NAME.old-<pid>`` that a killed process left behind (even with this process's
    PID) does not stop a later replacement of ``NAME``."""
    import os

    from experiments.output import atomic_output_dir, write_json
    out = tmp_path / "result"
    with atomic_output_dir(out) as tmp:
        write_json(tmp / "r.json", {"v": 1})
    stale = tmp_path / f".result.old-{os.getpid()}"
    stale.mkdir()
    (stale / "r.json").write_text("{}")
    with atomic_output_dir(out) as tmp:
        write_json(tmp / "r.json", {"v": 2})
    assert json.loads((out / "r.json").read_text()) == {"v": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([stale.name, "result"])


def test_sigterm_during_design_exits_143_without_output(tmp_path):
    out = tmp_path / "design_out"
    p = _start(["design", "--config", "paper", "--out", str(out)], tmp_path)
    started = wait_for(lambda: any(tmp_path.glob(".design_out.tmp-*")) or p.poll() is not None, 240)
    assert started and p.poll() is None, "design ended before it could be interrupted"
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=240)
    assert p.returncode == 143, err[-2000:]
    last = [ln for ln in err.splitlines() if ln.strip()][-1]
    assert last.startswith("qftjax design: stopped (SIGTERM)") and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob(".design_out.tmp-*"))


TIMING_KEYS = {"wall_time_s", "time_s", "timing_s", "search_time_s", "verify_time_s"}   # clock readings


def _strip_times(obj):
    if isinstance(obj, dict):
        return {k: _strip_times(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [_strip_times(v) for v in obj]
    return obj


@pytest.mark.slow
def test_sweep_killed_then_resumed_equals_uninterrupted(tmp_path):
    argv = ["sweep", "--config", "textbook_integrator", "--vary", "plant.parameters.k.range.1=8:10:3",
            "--n-starts", "2", "--no-progress"]
    full = tmp_path / "full"
    r = subprocess.run([sys.executable, "-m", "experiments.cli", *argv, "--out", str(full)], cwd=tmp_path,
                       env=ENV, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    out = tmp_path / "resumed"
    ckpt = tmp_path / ".resumed.sweep-checkpoint"
    rc, err = _sigterm_at_first_checkpoint([*argv, "--out", str(out)], tmp_path,
                                           lambda: ckpt.is_dir() and any(ckpt.glob("variant_*.json")))
    assert rc == 143, err[-2000:]
    assert not out.exists() and ckpt.is_dir()
    assert len(list(ckpt.glob("variant_*.json"))) == 1          # stopped in the pause after the first
    r = subprocess.run([sys.executable, "-m", "experiments.cli", *argv, "--out", str(out), "--resume"],
                       cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert not ckpt.exists()
    a = _strip_times(json.loads((full / "sweep.json").read_text()))
    b = _strip_times(json.loads((out / "sweep.json").read_text()))
    a.pop("config", None), b.pop("config", None)
    assert a == b


@pytest.mark.slow
def test_design_killed_after_the_search_resumes_to_the_same_design(tmp_path):
    """The tuner checkpoints after each round's search (and after each round); SIGTERM after the
    search, then ``design --resume``, gives the uninterrupted design exactly."""
    from test_cli_design import SMALL
    cfg = tmp_path / "tune.toml"
    cfg.write_text(SMALL + "\n[design.tune]\nintegrators = 1\nreal_zeros = 2\nn_starts = 8\nmax_rounds = 2\n")
    argv = ["design", "--config", str(cfg), "--no-progress"]
    full = tmp_path / "full"
    r = subprocess.run([sys.executable, "-m", "experiments.cli", *argv, "--out", str(full)], cwd=tmp_path,
                       env=ENV, capture_output=True, text=True, timeout=900)
    assert r.returncode in (0, 1), r.stderr[-2000:]
    assert not (tmp_path / ".full.design-checkpoint").exists()           # removed once the design is written
    out = tmp_path / "resumed"
    ckpt = tmp_path / ".resumed.design-checkpoint" / "tuner.pkl"
    rc, err = _sigterm_at_first_checkpoint([*argv, "--out", str(out)], tmp_path, ckpt.is_file)
    assert rc == 143, err[-2000:]
    assert not out.exists() and ckpt.is_file()
    r2 = subprocess.run([sys.executable, "-m", "experiments.cli", *argv, "--out", str(out), "--resume"],
                        cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=900)
    assert r2.returncode == r.returncode, r2.stderr[-2000:]
    assert "resuming the tuning" in r2.stdout
    a = json.loads((full / "design.json").read_text())
    b = json.loads((out / "design.json").read_text())
    assert a["controller"] == b["controller"] and a["prefilter"] == b["prefilter"]
    assert _strip_times(a["tuning"]["rounds"]) == _strip_times(b["tuning"]["rounds"])
    assert a["passed"] == b["passed"]
    assert a["tuning"]["resumed_from"] is None
    assert b["tuning"]["resumed_from"] == {"round": 1, "after_search": True}    # the first checkpoint


@pytest.mark.slow
def test_run_killed_in_the_design_stage_resumes_to_the_uninterrupted_result(tmp_path):
    """``qftjax run`` on a SISO problem with tuning (design, verify, report): SIGTERM once the
    design stage's tuner has checkpointed, then a plain re-run: the stages' results equal an
    uninterrupted run's."""
    from test_cli_design import SMALL
    cfg = tmp_path / "tune.toml"
    cfg.write_text(SMALL + "\n[design.tune]\nintegrators = 1\nreal_zeros = 2\nn_starts = 8\nmax_rounds = 2\n")
    argv = ["run", "--config", str(cfg), "--no-progress"]
    full = tmp_path / "full"
    r = subprocess.run([sys.executable, "-m", "experiments.cli", *argv, "--out", str(full)], cwd=tmp_path,
                       env=ENV, capture_output=True, text=True, timeout=900)
    assert r.returncode in (0, 1), r.stderr[-2000:]
    out = tmp_path / "resumed"
    rc, err = _sigterm_at_first_checkpoint([*argv, "--out", str(out)], tmp_path,
                                           lambda: any(out.glob(".work/design-*/tuner.pkl")))
    assert rc == 143, err[-2000:]
    assert not (out / "design").exists() and json.loads((out / "summary.json").read_text())["interrupted_in"] == "design"
    r2 = subprocess.run([sys.executable, "-m", "experiments.cli", *argv, "--out", str(out)], cwd=tmp_path,
                        env=ENV, capture_output=True, text=True, timeout=900)
    assert r2.returncode == r.returncode, r2.stderr[-2000:]
    a = json.loads((full / "summary.json").read_text())["stages"]
    b = json.loads((out / "summary.json").read_text())["stages"]
    assert _strip_times(a) == _strip_times(b)


def test_certify_killed_after_a_chunk_resumes_to_the_uninterrupted_certificate(tmp_path):
    """``qftjax certify`` (frequency-domain requirements, small chunks): SIGTERM once a chunk is
    stored, then a re-run into the same directory finishes from the stored chunks and gives the
    uninterrupted certificate."""
    from _configs import config_text
    cfg = tmp_path / "cert.toml"
    cfg.write_text(config_text("paper", {"certify.requirements": ["frequency"], "certify.n_samples": 600,
                                         "certify.chunk_size": 20}))
    design = tmp_path / "design.json"
    design.write_text(json.dumps({"controller": {"num": [0.3272880926849052, 1.6304755965085451, 1.3176428936924969],
                                                 "den": [1.0, 0.0]}}))
    argv = ["certify", "--config", str(cfg), "--design", str(design), "--no-worst-case", "--no-progress"]
    full = tmp_path / "full"
    r = subprocess.run([sys.executable, "-m", "experiments.cli", *argv, "--out", str(full)], cwd=tmp_path,
                       env=ENV, capture_output=True, text=True, timeout=900)
    assert r.returncode in (0, 1), r.stderr[-2000:]
    out = tmp_path / "resumed"
    rc, err = _sigterm_at_first_checkpoint([*argv, "--out", str(out)], tmp_path,
                                           lambda: any((out / ".samples").glob("chunk_*.parquet")))
    assert rc == 143, err[-2000:]
    n_kept = len(list((out / ".samples").glob("chunk_*.parquet")))
    assert n_kept == 1 and not (out / "certificate.json").exists()      # stopped after the first chunk
    r2 = subprocess.run([sys.executable, "-m", "experiments.cli", *argv, "--out", str(out)], cwd=tmp_path,
                        env=ENV, capture_output=True, text=True, timeout=900)
    assert r2.returncode == r.returncode, r2.stderr[-2000:]
    a = json.loads((full / "certificate.json").read_text())
    b = json.loads((out / "certificate.json").read_text())
    keep = ("certified", "n_samples", "n_failures", "violation_upper_bound", "failures_per_requirement", "design_hash")
    assert {k: a[k] for k in keep} == {k: b[k] for k in keep}
    assert a["metrics_summary"] == b["metrics_summary"]
