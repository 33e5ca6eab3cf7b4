"""Ray faults (issue 28): local Ray clusters of several worker processes, started here.

- A worker process killed during ``qftjax certify --executor ray`` (one found running a task in
  the cluster's process table, and separately the process holding a given chunk's task) or
  during ``qftjax sweep --executor ray``: the task runs again on another worker, the run
  completes, each chunk is written once, and the result equals the local executor's.
- The cluster killed mid-run (every process of it) under a certify and a sweep, or an address
  where nothing answers: one clear error line (exit 2), the finished chunks kept, and a re-run on
  the local executor (into the same ``--out``; ``--resume`` for the sweep) completes to the
  uninterrupted local result.

The runs are held at a known point by the test hook ``QFTJAX_TEST_HOLD_TASK``
(:func:`qftjax.testhooks.hold_task`, set in the cluster's environment): once armed, the first
chunk task of a kind (``CertifyTask``, ``SweepTask``) to start writes its pid and waits for the
test's release, so the kill always lands while that chunk runs and the run cannot have
finished. A cluster's processes are those of the session its ``ray start --block`` opened; only
they are ever killed.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from _procs import wait_for

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
RAY = str(Path(sys.executable).with_name("ray"))
_cache = os.environ.get("QFTJAX_COMPILE_CACHE")        # conftest's: shared with the workers too
ENV = {**os.environ, "JAX_PLATFORMS": "cpu",
       **({"JAX_COMPILATION_CACHE_DIR": _cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.2",
           "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"} if _cache else {})}
N, CHUNK = 4, 2                   # two chunks: one held while the other runs on another worker
CHUNKS = [(a, a + CHUNK) for a in range(0, N, CHUNK)]
SWEEP = ["sweep", "--config", "textbook_integrator", "--vary", "plant.parameters.k.range.1=8:10:2",
         "--n-starts", "2", "--chunk-size", "1", "--no-progress"]           # two chunks of one variant
DESIGN = {"controller": {"num": [0.3272880926849052, 1.6304755965085451, 1.3176428936924969], "den": [1.0, 0.0]}}
SAME = ("certified", "n_samples", "n_failures", "violation_upper_bound", "failures_per_requirement",
        "design_hash", "config_sha256", "seeds", "metrics_summary", "statement")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _session(sid: int) -> list[tuple[int, str]]:
    """(pid, command line) of every live process of session ``sid``."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if fields[0] != "Z" and int(fields[3]) == sid:
            out.append((int(d), cmd))
    return out


class Cluster:
    """``ray start --head --block`` with ``cpus`` CPUs in a session of its own (its processes,
    workers included, are that session's), every port its own; ``hold``: the hook's directory."""

    def __init__(self, cpus: int = 3):
        self.tmp = Path(tempfile.mkdtemp(prefix="qftray-", dir="/tmp"))   # short: Ray's socket paths
        self.hold = self.tmp / "hold"
        self.hold.mkdir()
        port = _free_port()
        self.address = f"127.0.0.1:{port}"
        ports = [f"--{k}={_free_port()}" for k in ("dashboard-port", "dashboard-agent-listen-port",
                                                  "dashboard-agent-grpc-port", "runtime-env-agent-port",
                                                  "metrics-export-port")]
        self.log = self.tmp / "head.log"
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen(
                [RAY, "start", "--head", "--block", f"--num-cpus={cpus}", f"--port={port}",
                 f"--temp-dir={self.tmp / 'r'}", "--include-dashboard=false", "--disable-usage-stats", *ports],
                env={**ENV, "QFTJAX_TEST_HOLD_TASK": str(self.hold)}, cwd=ROOT, start_new_session=True,
                stdout=log, stderr=subprocess.STDOUT)

    def wait_ready(self) -> "Cluster":
        up = wait_for(lambda: "Ray runtime started" in self.log.read_text() or self.proc.poll() is not None, 120)
        if not up or self.proc.poll() is not None:
            log = self.log.read_text()
            self.close()
            pytest.fail("ray start did not come up in 120 s:\n" + log[-3000:])
        return self

    def arm(self, *kinds: str) -> None:
        """A fresh hook directory, armed: the next chunk task of each kind to start holds."""
        for p in self.hold.iterdir():
            p.unlink()
        for kind in kinds:
            (self.hold / f"arm.{kind}").touch()

    def held(self, kind: str, timeout_s: float = 240) -> tuple[int, tuple[int, int]]:
        """(pid, chunk) of the task of ``kind`` holding, once it holds."""
        f = self.hold / f"held.{kind}"
        assert wait_for(f.is_file, timeout_s), f"no {kind} chunk task started in {timeout_s} s"
        pid, a, b = map(int, f.read_text().split())
        return pid, (a, b)

    def release(self) -> None:
        (self.hold / "release").touch()

    def runs(self, kind: str) -> dict[tuple[int, int], set[int]]:
        """The pids that started each chunk's task of ``kind`` (the hook's marks)."""
        out: dict[tuple[int, int], set[int]] = {}
        for p in self.hold.glob(f"ran_{kind}_*"):
            a, b, pid = map(int, p.name.rsplit("_", 3)[1:])
            out.setdefault((a, b), set()).add(pid)
        return out

    def workers(self) -> list[tuple[int, str]]:
        """The worker processes (``ray::IDLE``, or ``ray::<task>`` while running one)."""
        return [(pid, cmd) for pid, cmd in _session(self.proc.pid) if cmd.startswith("ray::") and "Agent" not in cmd]

    def kill(self) -> None:
        """SIGKILL every process of the cluster's session (nothing else)."""
        for _ in range(3):
            for pid, _cmd in _session(self.proc.pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            time.sleep(0.2)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass

    def close(self) -> None:
        self.kill()
        shutil.rmtree(self.tmp, ignore_errors=True)


def _cli(argv, cwd):
    return subprocess.Popen([sys.executable, "-m", "experiments.cli", *argv], cwd=cwd, env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _finish(p, timeout_s: float = 400) -> tuple[int, str]:
    try:
        _, err = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        _, err = p.communicate()
        pytest.fail(f"the command did not end in {timeout_s} s:\n" + err[-3000:])
    return p.returncode, err


@pytest.fixture(scope="module", autouse=True)
def _ray():
    pytest.importorskip("ray")


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """The certify config and design, and the local executor's certificate and sweep."""
    from _configs import config_text
    d = tmp_path_factory.mktemp("rayfaults")
    (d / "cert.toml").write_text(config_text("paper", {"certify.requirements": ["frequency"], "certify.n_samples": N,
                                                       "certify.chunk_size": CHUNK}))
    (d / "design.json").write_text(json.dumps(DESIGN))
    cert = ["certify", "--config", str(d / "cert.toml"), "--design", str(d / "design.json"), "--no-worst-case",
            "--no-progress"]
    p_cert, p_sweep = _cli(cert + ["--out", str(d / "local")], d), _cli(SWEEP + ["--out", str(d / "sweep_local")], d)
    rc, err = _finish(p_cert)
    assert rc in (0, 1), err[-3000:]
    rc_sweep, err = _finish(p_sweep)
    assert rc_sweep == 0, err[-3000:]
    return {"certify": cert, "rc": rc, "local": d / "local", "sweep_local": d / "sweep_local"}


@pytest.fixture(scope="module")
def cluster(request):
    c = Cluster()
    try:
        request.getfixturevalue("work")     # the local references run while the cluster comes up
        yield c.wait_ready()
    finally:
        c.close()


def _assert_certificate_equal(out: Path, local: Path) -> None:
    a = json.loads((local / "certificate.json").read_text())
    b = json.loads((out / "certificate.json").read_text())
    assert {k: a[k] for k in SAME} == {k: b[k] for k in SAME}
    # every sample's every figure, exactly (the report's table of the stored chunks)
    assert (local / "report" / "samples.csv").read_text() == (out / "report" / "samples.csv").read_text()


def _stored(out: Path) -> list[tuple[int, int]]:
    return sorted((int(f.name[6:15]), int(f.name[16:25])) for f in (out / ".samples").glob("chunk_*.parquet"))


def _assert_chunks_written_once(out: Path) -> None:
    names = sorted(p.name for p in (out / ".samples").iterdir())
    want = sorted([f"chunk_{a:09d}_{b:09d}.parquet{s}" for a, b in CHUNKS for s in ("", ".meta")] + ["manifest.json"])
    assert names == want           # no duplicate, temporary or *.invalid file


def _assert_sweep_equal(out: Path, local: Path) -> None:
    from test_sweep_family import _same_up_to_rounding

    def rows(path):
        data = json.loads((path / "sweep.json").read_text())
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in data["rows"]], data["variants"]
    (rl, vl), (rr, vr) = rows(local), rows(out)
    # another process's XLA thread pool may round reductions differently (test_sweep_family)
    _same_up_to_rounding(rl, rr)
    for a, b in zip(vl, vr):
        _same_up_to_rounding(a["result"]["controller"], b["result"]["controller"])
        assert a["result"]["verification"]["passed"] == b["result"]["verification"]["passed"]


def _assert_clear_error(rc: int, err: str, command: str) -> None:
    assert rc == 2, err[-3000:]
    last = [ln for ln in err.splitlines() if ln.strip()][-1]
    assert last.startswith(f"qftjax {command}: error: --address: got '127.0.0.1:"), last
    assert "a running Ray cluster" in last and "finished chunks are kept" in last, last
    assert "Traceback" not in err, err[-3000:]


def test_certify_survives_a_killed_worker(cluster, work, tmp_path):
    """While one chunk is held, the worker running the other chunk's task (its process title is
    ``ray::_call``), found in the cluster's process table, is killed."""
    cluster.arm("CertifyTask")
    out = tmp_path / "out"
    p = _cli(work["certify"] + ["--out", str(out), "--executor", "ray", "--address", cluster.address], tmp_path)
    held, chunk = cluster.held("CertifyTask")

    def busy():
        return [pid for pid, cmd in cluster.workers() if pid != held and cmd.startswith("ray::_call")]
    assert wait_for(lambda: bool(busy()), 60), cluster.workers()
    victim = busy()[0]
    os.kill(victim, signal.SIGKILL)
    time.sleep(1.0)
    cluster.release()
    rc, err = _finish(p)
    assert rc == work["rc"], err[-3000:]
    other, = (c for c in CHUNKS if c != chunk)
    runs = cluster.runs("CertifyTask")
    assert sorted(runs) == CHUNKS and runs[other] - {victim}      # run again, by another worker
    _assert_chunks_written_once(out)
    _assert_certificate_equal(out, work["local"])


def test_certify_reruns_the_chunk_whose_process_is_killed(cluster, work, tmp_path):
    cluster.arm("CertifyTask")
    out = tmp_path / "out"
    p = _cli(work["certify"] + ["--out", str(out), "--executor", "ray", "--address", cluster.address], tmp_path)
    held, chunk = cluster.held("CertifyTask")
    os.kill(held, signal.SIGKILL)
    rc, err = _finish(p)
    assert rc == work["rc"], err[-3000:]
    runs = cluster.runs("CertifyTask")[chunk]
    assert held in runs and len(runs) == 2          # run again, by another process, once
    _assert_chunks_written_once(out)
    _assert_certificate_equal(out, work["local"])


def test_sweep_survives_a_killed_worker(cluster, work, tmp_path):
    cluster.arm("SweepTask")
    out = tmp_path / "out"
    p = _cli(SWEEP + ["--out", str(out), "--executor", "ray", "--address", cluster.address], tmp_path)
    held, chunk = cluster.held("SweepTask")
    os.kill(held, signal.SIGKILL)
    rc, err = _finish(p)
    assert rc == 0, err[-3000:]
    runs = cluster.runs("SweepTask")[chunk]
    assert held in runs and len(runs) == 2
    assert json.loads((out / "sweep.json").read_text())["mode"]["executor"] == "ray"
    _assert_sweep_equal(out, work["sweep_local"])


def test_dead_cluster_is_one_error_line_and_the_local_executor_finishes(work, tmp_path):
    """A certify and a sweep on one cluster, each with a chunk held and its other chunk done;
    the whole cluster is killed: both end at once with the error line (not Ray's own exit a
    minute later), keep the finished chunk, and finish on the local executor (``--resume`` for
    the sweep) to the uninterrupted local results."""
    cert_out, sweep_out = tmp_path / "cert", tmp_path / "sweep"
    ckpt = tmp_path / ".sweep.sweep-checkpoint"
    c = Cluster(cpus=4).wait_ready()
    c.arm("CertifyTask", "SweepTask")
    p_cert = _cli(work["certify"] + ["--out", str(cert_out), "--executor", "ray", "--address", c.address], tmp_path)
    p_sweep = _cli(SWEEP + ["--out", str(sweep_out), "--executor", "ray", "--address", c.address], tmp_path)
    try:
        _, held_chunk = c.held("CertifyTask")
        _, (held_variant, _) = c.held("SweepTask")
        finished = [ch for ch in CHUNKS if ch != held_chunk]
        variant = ckpt / f"variant_{1 - held_variant:05d}.json"
        assert wait_for(lambda: (_stored(cert_out) == finished and variant.is_file())
                        or p_cert.poll() is not None or p_sweep.poll() is not None, 240)
        t0 = time.monotonic()
        c.kill()                                    # every process of it, the held tasks' too
        rc, err = _finish(p_cert, 120)
        _assert_clear_error(rc, err, "certify")
        rc, err = _finish(p_sweep, 120)
        _assert_clear_error(rc, err, "sweep")
        assert time.monotonic() - t0 < 55           # before Ray's own GCS timeout would end them
    finally:
        c.close()
        for p in (p_cert, p_sweep):
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert _stored(cert_out) == finished and not (cert_out / "certificate.json").exists()
    assert not sweep_out.exists() and [f.name for f in ckpt.glob("variant_*.json")] == [variant.name]
    p_cert = _cli(work["certify"] + ["--out", str(cert_out), "--executor", "local"], tmp_path)
    p_sweep = _cli(SWEEP + ["--out", str(sweep_out), "--executor", "local", "--resume"], tmp_path)
    rc, err = _finish(p_cert)
    assert rc == work["rc"], err[-3000:]
    rc, err = _finish(p_sweep)
    assert rc == 0, err[-3000:]
    _assert_chunks_written_once(cert_out)
    _assert_certificate_equal(cert_out, work["local"])
    _assert_sweep_equal(sweep_out, work["sweep_local"])


def test_address_where_nothing_answers_is_one_error_line(work, tmp_path):
    """``ray.init`` would retry such an address for minutes: refused at once instead."""
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "experiments.cli", *work["certify"], "--out", str(tmp_path / "o"),
                        "--executor", "ray", "--address", f"127.0.0.1:{_free_port()}"], cwd=tmp_path, env=ENV,
                       capture_output=True, text=True, timeout=120)
    _assert_clear_error(r.returncode, r.stderr, "certify")
    assert "nothing answers at that address" in r.stderr and time.monotonic() - t0 < 60
