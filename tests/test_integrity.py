"""Stored chunks and checkpoints carry a checksum, the version and the config hash that made them
(:mod:`qftjax.integrity`); one that fails its check is reported (one warning line naming the
file and the reason), moved aside and recomputed, never read; the result equals an
uninterrupted run's. Includes a real SIGKILL of ``qftjax certify`` right after a chunk write."""
from __future__ import annotations

import json
import logging
import os
import pickle
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from qftjax import integrity
from qftjax.integrity import InvalidRecord, load_valid, read_record, write_record

LOGGER = "qftjax.integrity"


def _flip(path, at: float = 0.5):
    b = bytearray(path.read_bytes())
    i = int(len(b) * at)
    b[i] ^= 0xFF
    path.write_bytes(bytes(b))


def _truncate(path, keep: float = 0.6):
    b = path.read_bytes()
    path.write_bytes(b[:int(len(b) * keep)])


def _warnings(caplog):
    return [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]


# ----------------------------------------------------------------------------- the module
@pytest.mark.parametrize("sidecar", [False, True], ids=["sealed", "sidecar"])
def test_round_trip(tmp_path, sidecar):
    p = tmp_path / "rec.bin"
    payload = bytes(range(256)) * 5 + b"\n\nend"
    write_record(p, payload, kind="tuner", config_hash="abc", sidecar=sidecar)
    assert read_record(p, kind="tuner", config_hash="abc", sidecar=sidecar) == payload
    assert read_record(p, kind="tuner", config_hash=None, sidecar=sidecar) == payload
    if sidecar:
        assert p.read_bytes() == payload                  # the payload file is left as it is
        head = json.loads(integrity.sidecar_path(p).read_text())
    else:
        head = json.loads(p.read_bytes().split(b"\n")[1])
    assert head["config_hash"] == "abc" and head["version"] == integrity.package_version()
    assert head["format"] == integrity.FORMAT and head["size"] == len(payload) and head["kind"] == "tuner"
    assert sorted(x.name for x in tmp_path.iterdir()) == (["rec.bin", "rec.bin.meta"] if sidecar else ["rec.bin"])


@pytest.mark.parametrize("sidecar", [False, True], ids=["sealed", "sidecar"])
@pytest.mark.parametrize("damage, code", [
    ("flip", "checksum"), ("truncate", "truncated"), ("version", "version"), ("config", "config"),
    ("kind", "kind"), ("missing_header", None), ("old_format", "unparsable"), ("format", "format")])
def test_invalid_records_are_refused_with_the_reason(tmp_path, monkeypatch, sidecar, damage, code):
    p = tmp_path / "rec.bin"
    payload = pickle.dumps({"x": np.arange(50.0)})
    kw = {"kind": "joint", "config_hash": "c1", "sidecar": sidecar}
    if damage == "version":
        monkeypatch.setattr(integrity, "package_version", lambda: "0.0.1")
    write_record(p, payload, **kw)
    monkeypatch.undo()
    if damage == "flip":
        _flip(p, 0.8)
    elif damage == "truncate":
        _truncate(p, 0.9)
    elif damage == "config":
        kw["config_hash"] = "c2"
    elif damage == "kind":
        kw["kind"] = "tuner"
    elif damage == "missing_header":
        if sidecar:
            integrity.sidecar_path(p).unlink()
        else:
            p.write_bytes(b"QFTJAX-RECORD 1\n{\"format\": 1")   # killed inside its header
        code = "missing-header" if sidecar else "truncated"
    elif damage == "old_format":                                  # what an older version wrote
        if sidecar:
            integrity.sidecar_path(p).write_text("not json")
        else:
            p.write_bytes(payload)
    elif damage == "format":
        target = integrity.sidecar_path(p) if sidecar else p
        target.write_bytes(target.read_bytes().replace(b'"format": 1', b'"format": 99', 1))
    with pytest.raises(InvalidRecord) as e:
        read_record(p, **kw)
    assert e.value.code == code and e.value.path == p
    assert str(p) in str(e.value) and e.value.reason


def test_discard_reports_one_line_and_moves_the_record_aside(tmp_path, caplog):
    p = tmp_path / "chunk.parquet"
    write_record(p, b"payload", kind="chunk", config_hash="h", sidecar=True)
    _flip(p)
    caplog.set_level(logging.WARNING, LOGGER)
    assert load_valid(p, kind="chunk", config_hash="h", sidecar=True, what="chunk") is None
    (msg,) = _warnings(caplog)
    assert "\n" not in msg and str(p) in msg and "checksum mismatch" in msg and "recomputing" in msg
    assert not p.exists() and (tmp_path / "chunk.parquet.invalid").is_file()
    assert (tmp_path / "chunk.parquet.meta.invalid").is_file()
    assert load_valid(tmp_path / "absent", kind="chunk", config_hash="h") is None    # none: no warning
    assert len(_warnings(caplog)) == 1


@pytest.mark.parametrize("fail_at", ["write", "fsync", "replace"])
def test_a_write_failing_midway_leaves_no_partial_file(tmp_path, monkeypatch, fail_at):
    p = tmp_path / "ckpt.pkl"
    write_record(p, b"old state", kind="tuner", config_hash="h")
    real_open = open

    class Boom(OSError):
        pass

    def broken(*a, **k):
        raise Boom("disk gone")
    if fail_at == "write":
        class Half:
            def __init__(self, fh):
                self.fh = fh

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                self.fh.close()

            def write(self, data):
                self.fh.write(data[:len(data) // 2])        # half of it lands, then the write fails
                raise Boom("ENOSPC")

        monkeypatch.setattr("builtins.open", lambda f, m="r", *a, **k: Half(real_open(f, m, *a, **k))
                            if "w" in m else real_open(f, m, *a, **k))
    elif fail_at == "fsync":
        monkeypatch.setattr(integrity.os, "fsync", broken)
    else:
        monkeypatch.setattr(integrity.os, "replace", broken)
    with pytest.raises(Boom):
        write_record(p, b"new state, longer than the old one", kind="tuner", config_hash="h")
    monkeypatch.undo()
    assert [x.name for x in tmp_path.iterdir()] == ["ckpt.pkl"]          # no temporary file left
    assert read_record(p, kind="tuner", config_hash="h") == b"old state"  # the old record intact


def test_sidecar_without_payload_is_no_record(tmp_path, monkeypatch):
    """A kill between the header and the payload of a chunk: the header alone lists nothing."""
    from sims.montecarlo.store import ChunkStore
    st = ChunkStore(tmp_path / "s", "h")
    calls = []
    real = integrity.atomic_write_bytes

    def die_on_payload(path, data):
        calls.append(path.name)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(path, data)
    monkeypatch.setattr(integrity, "atomic_write_bytes", die_on_payload)
    with pytest.raises(KeyboardInterrupt):
        st.write(0, 3, {"x": np.arange(3.0)})
    monkeypatch.undo()
    assert calls == ["chunk_000000000_000000003.parquet.meta", "chunk_000000000_000000003.parquet"]
    assert ChunkStore(tmp_path / "s", "h").chunks() == []
    st.write(0, 3, {"x": np.arange(3.0)})
    np.testing.assert_array_equal(ChunkStore(tmp_path / "s", "h").read(3)["x"], np.arange(3.0))


# ----------------------------------------------------------------------------- the chunk store
def _study(chunk):
    from sims.study import load_study
    st = load_study("paper")
    return replace(st, certify=replace(st.certify, requirements=("frequency",), chunk_size=chunk))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    from sims.montecarlo.certify import run_certificate
    from sims.montecarlo.store import ChunkStore
    return run_certificate(_study(4), 12, 99, ChunkStore(tmp_path_factory.mktemp("full"), "h"))


def _assert_same(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_corrupt_chunks_are_reported_and_recomputed(tmp_path, caplog, uninterrupted):
    """Chunks stored through the real store; one byte-flipped, one truncated, one without its
    header, one of another run: the resumed certificate reports each (naming the file), computes
    exactly those again and equals the uninterrupted one."""
    from sims.montecarlo.certify import run_certificate
    from sims.montecarlo.store import ChunkStore
    root = tmp_path / "s"
    store = ChunkStore(root, "h")
    for a in range(0, 12, 4):                       # as if killed after the last chunk was written
        store.write(a, a + 4, {k: v[a:a + 4] for k, v in uninterrupted.items()})
    names = [f"chunk_{a:09d}_{a + 4:09d}.parquet" for a in range(0, 12, 4)]
    _flip(root / names[0])
    _truncate(root / names[1])
    (root / (names[2] + ".meta")).unlink()
    caplog.set_level(logging.WARNING, LOGGER)
    resumed = ChunkStore(root, "h")
    assert resumed.chunks() == []
    msgs = _warnings(caplog)
    assert len(msgs) == 3
    for name, why in zip(names, ("checksum mismatch", "truncated", "header")):
        (m,) = [m for m in msgs if name in m]
        assert why in m and str(root) in m
        assert (root / (name + ".invalid")).is_file()
    calls = []
    got = run_certificate(_study(4), 12, 99, resumed, progress=lambda d, n, f: calls.append(d))
    assert calls == [0, 4, 8, 12]                    # all three recomputed
    _assert_same(uninterrupted, got)
    # a chunk of another run (same directory, manifest rewritten) is not read either
    caplog.clear()
    other = root / names[1]
    write_record(other, (root / names[0]).read_bytes(), kind="chunk", config_hash="other-run", sidecar=True)
    calls.clear()
    got = run_certificate(_study(4), 12, 99, ChunkStore(root, "h"), progress=lambda d, n, f: calls.append(d))
    (m,) = _warnings(caplog)
    assert names[1] in m and "other-run" in m
    assert calls == [8, 12]
    _assert_same(uninterrupted, got)


def test_chunk_corrupted_after_it_was_checked_is_not_read(tmp_path, caplog, uninterrupted):
    """The final read verifies the bytes it parses: a chunk damaged after the store listed it
    (same size and time stamp) is reported there and recomputed."""
    from sims.montecarlo.certify import run_certificate
    from sims.montecarlo.store import ChunkStore
    store = ChunkStore(tmp_path / "s", "h")
    for a in range(0, 12, 4):
        store.write(a, a + 4, {k: v[a:a + 4] for k, v in uninterrupted.items()})
    assert store.chunks() == [(0, 4), (4, 8), (8, 12)]
    p = tmp_path / "s" / "chunk_000000004_000000008.parquet"
    st = p.stat()
    _flip(p, 0.3)
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    caplog.set_level(logging.WARNING, LOGGER)
    calls = []
    got = run_certificate(_study(4), 12, 99, store, progress=lambda d, n, f: calls.append(d))
    (m,) = _warnings(caplog)
    assert p.name in m and "checksum" in m
    assert calls == [12, 8, 12]
    _assert_same(uninterrupted, got)


def test_corrupt_manifest_is_rewritten(tmp_path, caplog):
    from sims.montecarlo.store import ChunkStore
    st = ChunkStore(tmp_path / "s", "h")
    st.write(0, 2, {"x": np.arange(2.0)})
    (tmp_path / "s" / "manifest.json").write_text('{"run_ha')
    caplog.set_level(logging.WARNING, LOGGER)
    assert ChunkStore(tmp_path / "s", "h").chunks() == [(0, 2)]
    assert "manifest" in _warnings(caplog)[0]


# ----------------------------------------------------------------------------- checkpoints
@pytest.fixture(scope="module")
def small_tuning():
    import optimize.qft_tuner as qt
    from optimize.solver import SolverOptions
    from optimize.structures import PAPER_CONTROLLER
    from qftjax.linear.tf import TransferFunction as TF
    from qftjax.plants import UncertainPlant
    from qftjax.specs import Spec, Weight
    from qftjax.uncertainty import ParameterBox
    box = ParameterBox.from_dict({"k": {"nominal": 34.5, "range": [28.6, 43.5]},
                                  "tau": {"nominal": 0.03, "range": [0.02, 0.04]}})
    plant = UncertainPlant.from_expressions(["k"], ["tau", "1", "0", "0"], box)
    specs = [Spec("stability", Weight(1.2)), Spec("output_disturbance", Weight(TF([1.5, 0], [1, 5])))]
    opts = qt.TuneOptions(n_starts=8, seed=0, max_rounds=1, n_sobol=0, n_dense=40, prefilter=None,
                          n_verify_random=20, worst_case_random=16,
                          solver=SolverOptions(n_outer=2, n_inner=10, lbfgs_steps=3))
    args = (plant, specs, [0.1, 0.5, 1, 2, 5, 10, 20, 50, 100], PAPER_CONTROLLER, opts)
    return args, qt.tune(*args, progress=False)


def _same_tuning(a, b):
    np.testing.assert_array_equal(np.asarray(a.controller.num), np.asarray(b.controller.num))
    np.testing.assert_array_equal(np.asarray(a.controller.den), np.asarray(b.controller.den))
    assert a.status == b.status


def test_tuner_checkpoint_corrupt_is_reported_and_the_tuning_recomputed(tmp_path, caplog, small_tuning):
    import optimize.qft_tuner as qt
    args, ref = small_tuning
    ck = tmp_path / "tuner.pkl"
    first = qt.tune(*args, progress=False, checkpoint=ck, checkpoint_key="k1")
    _same_tuning(ref, first)
    assert ck.is_file() and first.resumed_from is None
    again = qt.tune(*args, progress=False, checkpoint=ck, checkpoint_key="k1")      # a valid checkpoint
    assert again.resumed_from is not None
    _same_tuning(ref, again)
    caplog.set_level(logging.WARNING, LOGGER)
    _flip(ck, 0.7)
    fresh = qt.tune(*args, progress=False, checkpoint=ck, checkpoint_key="k1")
    (m,) = _warnings(caplog)
    assert str(ck) in m and "checksum mismatch" in m and "first round" in m
    assert fresh.resumed_from is None and (tmp_path / "tuner.pkl.invalid").is_file()
    _same_tuning(ref, fresh)
    caplog.clear()                    # another key (config): reported, not resumed
    other = qt.tune(*args, progress=False, checkpoint=ck, checkpoint_key="k2")
    assert other.resumed_from is None and "written for config" in _warnings(caplog)[0]
    ck.write_bytes(pickle.dumps({"key": "k2", "next_round": 0}))       # the old (unchecked) format
    caplog.clear()
    assert qt._load_round_checkpoint(ck, "k2") is None
    assert "older format" in _warnings(caplog)[0]


def test_joint_checkpoint_round_trip_and_corruption(tmp_path, caplog):
    from optimize.joint import train as tr
    p = tmp_path / tr.CHECKPOINT
    st = {"step": 3, "theta": {"a": np.arange(4.0)}, "history": [{"loss": 1.5}]}
    tr.save_checkpoint(p, st, "cfg1")
    got = tr.load_checkpoint(p, "cfg1")
    assert got["step"] == 3 and got["history"] == st["history"]
    np.testing.assert_array_equal(got["theta"]["a"], st["theta"]["a"])
    with pytest.raises(InvalidRecord, match="written for config") as e:
        tr.load_checkpoint(p, "cfg2")
    assert e.value.code == "config"        # tune_study refuses this one (--resume of another config)
    _truncate(p, 0.9)
    caplog.set_level(logging.WARNING, LOGGER)
    assert tr.load_valid_checkpoint(p, "cfg1") is None
    (m,) = _warnings(caplog)
    assert str(p) in m and "truncated" in m and "step 0" in m and not p.exists()
    write_record(p, b"\x80\x04not a pickle", kind="joint", config_hash="cfg1")   # intact, unloadable
    caplog.clear()
    assert tr.load_valid_checkpoint(p, "cfg1") is None
    assert "unloadable pickle" in _warnings(caplog)[0]


def test_sweep_variant_checkpoint_corrupt_is_tuned_again(tmp_path, caplog):
    from experiments.commands.sweep import _checkpointed
    ck = tmp_path / ".out.sweep-checkpoint"
    payload = json.dumps({"key": "K", "row": {"passed": True, "hf_gain": 12.5}, "detail": {"v": 1}}).encode()
    write_record(ck / "variant_00000.json", payload, kind="sweep", config_hash="K", sidecar=True)
    assert _checkpointed(ck, 0, "K") == {"row": {"passed": True, "hf_gain": 12.5}, "detail": {"v": 1}}
    f = ck / "variant_00000.json"
    f.write_bytes(f.read_bytes().replace(b"12.5", b"92.5"))         # still valid JSON, a wrong number
    caplog.set_level(logging.WARNING, LOGGER)
    assert _checkpointed(ck, 0, "K") is None
    (m,) = _warnings(caplog)
    assert "variant_00000.json" in m and "checksum" in m


# ----------------------------------------------------------------------------- SIGKILL, certify
def test_certify_sigkilled_after_a_chunk_write_resumes_to_the_uninterrupted_certificate(tmp_path):
    """``qftjax certify`` killed with SIGKILL right after its first chunk is stored (test hook);
    the leftovers of kills at other points of a write are added (a partial temporary file, a
    header without its chunk, a chunk cut short): the re-run reports the bad one, and its
    certificate equals the uninterrupted run's."""
    from _configs import config_text
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    cfg = tmp_path / "cert.toml"
    cfg.write_text(config_text("paper", {"certify.requirements": ["frequency"], "certify.n_samples": 60,
                                         "certify.chunk_size": 10}))
    design = tmp_path / "design.json"
    design.write_text(json.dumps({"controller": {"num": [0.3272880926849052, 1.6304755965085451,
                                                         1.3176428936924969], "den": [1.0, 0.0]}}))
    argv = [sys.executable, "-m", "experiments.cli", "certify", "--config", str(cfg), "--design", str(design),
            "--no-worst-case", "--no-progress"]
    full = tmp_path / "full"
    r = subprocess.run([*argv, "--out", str(full)], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=900)
    assert r.returncode in (0, 1), r.stderr[-2000:]
    out = tmp_path / "resumed"
    samples = out / ".samples"
    p = subprocess.Popen([*argv, "--out", str(out)], cwd=tmp_path, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True,
                         env={**env, "QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT": "60:chunk"})
    t0 = time.time()
    while not list(samples.glob("chunk_*.parquet")):
        assert p.poll() is None, "certify ended before its first chunk: " + p.stderr.read()[-2000:]
        assert time.time() - t0 < 600
        time.sleep(0.1)
    time.sleep(0.3)
    p.send_signal(signal.SIGKILL)
    assert p.wait(timeout=60) == -signal.SIGKILL
    p.stderr.close()
    (kept,) = samples.glob("chunk_*.parquet")
    assert kept.name == "chunk_000000000_000000010.parquet" and not (out / "certificate.json").exists()
    # what kills inside later chunk writes leave behind
    (samples / ".chunk_000000010_000000020.parquet.tmp-99999").write_bytes(b"PAR1 half a chunk")
    (samples / "chunk_000000020_000000030.parquet.meta").write_text(
        (samples / (kept.name + ".meta")).read_text())                        # header written, chunk not
    cut = samples / "chunk_000000030_000000040.parquet"                       # a chunk cut short
    cut.write_bytes(kept.read_bytes()[:200])
    (samples / (cut.name + ".meta")).write_text((samples / (kept.name + ".meta")).read_text())
    r2 = subprocess.run([*argv, "--out", str(out)], cwd=tmp_path, env=env, capture_output=True, text=True,
                        timeout=900)
    assert r2.returncode == r.returncode, r2.stderr[-2000:]
    bad = [ln for ln in r2.stderr.splitlines() if "is invalid" in ln]
    assert len(bad) == 1 and cut.name in bad[0] and "truncated" in bad[0], r2.stderr[-2000:]
    a = json.loads((full / "certificate.json").read_text())
    b = json.loads((out / "certificate.json").read_text())
    keep = ("certified", "n_samples", "n_failures", "violation_upper_bound", "failures_per_requirement",
            "design_hash")
    assert {k: a[k] for k in keep} == {k: b[k] for k in keep}
    assert a["metrics_summary"] == b["metrics_summary"]
    assert (full / "report" / "samples.csv").read_text() == (out / "report" / "samples.csv").read_text()
