"""Hard kills: ``design``, ``tune``, ``certify``, ``sweep`` and ``run`` killed with SIGKILL at points
of their write path (the test hook ``QFTJAX_TEST_KILL_AT``, :func:`qftjax.testhooks.kill_point`:
a file written and fsynced but not yet renamed, a chunk's header stored without its payload, a
record just stored, a JSON output or an output directory about to be put in place, a stage of
``qftjax run`` starting or just stored); each re-run (``--resume`` where the command has it) goes
on from what was stored, and the last one, not killed, ends at the uninterrupted result.

Per command: one uninterrupted reference run traces every point it reaches
(``QFTJAX_TEST_KILL_TRACE``); five kill points are drawn from that trace with a fixed seed (one
of them during the write of a checkpoint or chunk, the others spread over the points reached);
then one chain in one output directory: the run killed at point 1, its re-run killed at point 2,
..., and a last re-run that must finish. The chain's processes share the trace, so a point's
occurrences are counted over the chain (a re-run that starts past point k's occurrence is killed
at its next one). Every process killed must have died by SIGKILL at its point; no stderr may
report an invalid record (a kill leaves none), except the one this test damages on disk half-way
(a tuner or joint-tuning checkpoint, a certificate chunk, a sweep variant, a stage result of
``qftjax run``): that one is reported once, by name, and recomputed, never read. The results
(JSON compared after dropping clock times and provenance, CSV without its time column, TOML as
text, plots present) equal the reference's.

Tiny problems; each command is one reference plus six short processes, two commands' chains at a
time (two cores). The compile cache of ``conftest`` is shared by every process."""
from __future__ import annotations

import csv
import io
import json
import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest

from experiments.run_config import QUICK_XLA_FLAGS
from qftjax.testhooks import KILL_POINTS

pytestmark = pytest.mark.slow

KILL_AT, KILL_TRACE = "QFTJAX_TEST_KILL_AT", "QFTJAX_TEST_KILL_TRACE"
ENV = {k: v for k, v in os.environ.items() if k not in (KILL_AT, KILL_TRACE)}
ENV.update(JAX_PLATFORMS="cpu", PYTHONWARNINGS="ignore")
N_KILLS = 5
# clock readings, provenance and what says how a result was reached (resumed or not, compiles)
VOLATILE = {"wall_time_s", "time_s", "timing_s", "search_time_s", "verify_time_s", "finish_wall_time_s",
            "elapsed_s", "provenance", "resumed_from", "reused", "xla_compilations", "compile_cache",
            "peak_rss_mib"}
INVALID = "is invalid"                     # the integrity warning (qftjax.integrity.discard)


# ----------------------------------------------------------------------------- processes
@dataclass
class Proc:
    argv: list
    rc: int
    stdout: str
    stderr: str
    wall_s: float


def _cli(argv, cwd: Path, kill: str | None = None, trace: Path | None = None, timeout: float = 900,
         env: dict | None = None) -> Proc:
    env = {**ENV, **(env or {})}
    if kill:
        env[KILL_AT] = kill
    if trace:
        env[KILL_TRACE] = str(trace)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "experiments.cli", *map(str, argv)], cwd=cwd, env=env,
                       capture_output=True, text=True, timeout=timeout)
    return Proc(list(argv), r.returncode, r.stdout, r.stderr, time.monotonic() - t0)


@dataclass(frozen=True)
class Hit:
    point: str
    where: str
    pid: int
    killed: bool


def _hits(trace: Path) -> list[Hit]:
    out = []
    for line in trace.read_text().splitlines() if trace.is_file() else []:
        f = line.split("\t")
        out.append(Hit(f[0], f[1], int(f[2]), f[3:] == ["kill"]))
        assert out[-1].point in KILL_POINTS, line
    return out


def _plan(hits: list[Hit], is_checkpoint: Callable[[str], bool], seed: int, k: int = N_KILLS) -> list[tuple]:
    """``k`` kill points (point, n, where) drawn from the reference's trace with ``seed``: one
    during the write of a checkpoint or chunk (its temporary file fsynced, not yet renamed), one
    at each other point reached (in a random order, while there are kills left), the rest
    anywhere; in the order the run reaches them."""
    assert len(hits) >= k, f"the reference run reaches {len(hits)} points, fewer than {k}"
    rng = random.Random(seed)
    count, nth = Counter(), []
    for h in hits:
        count[h.point] += 1
        nth.append(count[h.point])
    writes = [i for i, h in enumerate(hits) if h.point == "write-tmp" and is_checkpoint(h.where)]
    assert writes, f"the reference run writes no checkpoint or chunk: {hits}"
    chosen = {rng.choice(writes)}
    names = sorted({h.point for h in hits})
    rng.shuffle(names)
    for name in names:
        free = [i for i, h in enumerate(hits) if h.point == name and i not in chosen]
        if len(chosen) < k and free and not any(hits[i].point == name for i in chosen):
            chosen.add(rng.choice(free))
    rest = [i for i in range(len(hits)) if i not in chosen]
    chosen |= set(rng.sample(rest, max(0, k - len(chosen))))
    return [(hits[i].point, nth[i], hits[i].where) for i in sorted(chosen)]


# ----------------------------------------------------------------------------- results
def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in VOLATILE}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _results(out: Path, summary_keys=("stages", "passed", "failed_stage")) -> dict:
    """What a run left in ``out`` to compare: every file's relative path (hidden ones, the
    resumable work, excepted), JSON without its volatile keys, CSV without its time columns,
    text outputs as they are (plots and the HTML report: present, not compared)."""
    res = {}
    for p in sorted(out.rglob("*")):
        rel = p.relative_to(out)
        if not p.is_file() or any(part.startswith(".") for part in rel.parts) or p.suffix == ".invalid":
            continue                       # the resumable work; a damaged record moved aside
        name = rel.as_posix()
        if p.suffix == ".json":
            d = json.loads(p.read_text())
            if name == "summary.json":            # `qftjax run`: the stages' results and the verdict
                d = {k: d.get(k) for k in summary_keys}
            res[name] = _strip(d)
        elif p.suffix == ".csv":
            rows = list(csv.DictReader(io.StringIO(p.read_text())))
            res[name] = [{k: v for k, v in r.items() if k not in VOLATILE} for r in rows]
        elif p.suffix in (".toml", ".txt"):
            res[name] = p.read_text()
        else:
            res[name] = None
    return res


def _assert_same(ref: dict, got: dict):
    assert sorted(got) == sorted(ref), "other files than the uninterrupted run's"
    for name in ref:
        assert got[name] == ref[name], f"{name} differs from the uninterrupted run's"


def _flip(path: Path):
    b = bytearray(path.read_bytes())
    b[len(b) // 2] ^= 0x01
    path.write_bytes(bytes(b))


# ----------------------------------------------------------------------------- the commands
@dataclass(frozen=True)
class Case:
    name: str
    argv: Callable[[Path, Path], list]           # (config dir, out) -> the command's arguments
    resume: tuple = ()                           # added to every re-run
    records: Callable[[Path], list] = lambda out: []   # checked records on disk now (damaged once)
    checkpoint: Callable[[str], bool] = lambda where: False   # a write of a checkpoint or chunk
    seed: int = 0
    damage_after: int = 2                        # the record is damaged after this kill (or the next that has one)
    env: dict | None = None                      # added to every process's environment


def _hidden(out: Path, suffix: str) -> Path:
    return out.parent / f".{out.name}.{suffix}"


CASES = {
    "design": Case(
        "design", lambda c, out: ["design", "--config", c / "siso.toml", "--out", out, "--no-progress"],
        resume=("--resume",),
        records=lambda out: sorted(_hidden(out, "design-checkpoint").glob("tuner.pkl")),
        checkpoint=lambda w: w.endswith("tuner.pkl"), seed=1),
    "tune": Case(
        "tune", lambda c, out: ["tune", "--config", c / "tiny.toml", "--out", out, "--no-progress"],
        resume=("--resume",),
        records=lambda out: sorted(out.glob("checkpoint.pkl")),
        checkpoint=lambda w: w.endswith("checkpoint.pkl"), seed=2,
        # the XLA:CPU options of `qftjax run --quick`: the simulator's programs compile faster
        env={"XLA_FLAGS": " ".join(f"--{k}={v}" for k, v in QUICK_XLA_FLAGS.items())}),
    "certify": Case(
        "certify", lambda c, out: ["certify", "--config", c / "cert.toml", "--design", c / "design.json",
                                   "--no-worst-case", "--no-progress", "--out", out],
        records=lambda out: sorted((out / ".samples").glob("chunk_*.parquet")),
        checkpoint=lambda w: w.endswith(".parquet"), seed=3),
    "sweep": Case(
        "sweep", lambda c, out: ["sweep", "--config", "textbook_integrator", "--vary",
                                 "plant.parameters.k.range.1=8:10:3", "--n-starts", "2", "--no-progress",
                                 "--out", out],
        resume=("--resume",),
        records=lambda out: sorted(_hidden(out, "sweep-checkpoint").glob("variant_*.json")),
        checkpoint=lambda w: Path(w).name.startswith("variant_") and w.endswith(".json"), seed=4),
    "run": Case(
        "run", lambda c, out: ["run", "--config", c / "siso.toml", "--out", out, "--no-progress"],
        records=lambda out: sorted(p for p in out.glob("*/stage.json")    # a stage's stored result (not
                                   if not p.parent.name.startswith(".")),  # one in a killed stage's temporary)
        checkpoint=lambda w: w.endswith("tuner.pkl"), seed=5, damage_after=4),
}


@pytest.fixture(scope="module")
def configs(tmp_path_factory) -> Path:
    """The tiny configs: a SISO problem tuned by the QFT tuner (design, run), the paper's
    certificate on frequency-domain requirements only (certify), a three-step joint tuning
    (tune); the sweep varies the shipped textbook_integrator."""
    from _configs import config_text
    from test_cli_design import SMALL
    from test_joint_resume import TUNING
    d = tmp_path_factory.mktemp("configs")
    (d / "siso.toml").write_text(SMALL + "\n[design.tune]\nintegrators = 1\nreal_zeros = 2\nn_starts = 8\n"
                                         "max_rounds = 2\n")
    (d / "cert.toml").write_text(config_text("paper", {"certify.requirements": ["frequency"],
                                                       "certify.n_samples": 40, "certify.chunk_size": 10,
                                                       # fewer uncertain parameters: fewer scatter plots
                                                       "vehicle.mass": 1.5, "vehicle.b": 1.4e-5,
                                                       "vehicle.d": 2.35e-7}))
    (d / "design.json").write_text(json.dumps({"controller": {
        "num": [0.3272880926849052, 1.6304755965085451, 1.3176428936924969], "den": [1.0, 0.0]}}))
    tuning = dict(TUNING, train_scenarios=["disturbance_hover"], position_integral=False,
                  acceleration_feedforward=False, qft="fixed", validation_every=4)   # less to trace
    (d / "tiny.toml").write_text(config_text("paper", {"scenarios.square.side_m": 1.0, "navigation.enabled": False,
                                                       "sim.turbulence": False, "sim.sensor_noise": False,
                                                       **{f"tuning.{k}": v for k, v in tuning.items()}}))
    return d


def _reference(case: Case, configs: Path, tmp: Path):
    out, trace = tmp / "reference", tmp / "reference.trace"
    tmp.mkdir()
    p = _cli(case.argv(configs, out), tmp, trace=trace, env=case.env)
    assert p.rc in (0, 1) and out.is_dir(), p.stderr[-3000:]
    assert INVALID not in p.stderr, p.stderr[-3000:]
    return p, _hits(trace), _results(out)


def _kill_chain(case: Case, configs: Path, tmp_path: Path):
    """The reference, then the chain of kills in one directory; returns what the test reports."""
    ref, hits, ref_results = _reference(case, configs, tmp_path / "ref")
    plan = _plan(hits, case.checkpoint, case.seed)
    out, trace = tmp_path / "chain" / "out", tmp_path / "chain" / "chain.trace"
    out.parent.mkdir()
    damaged, reported, procs = None, [], []
    for k, (point, n, _) in enumerate([*plan, (None, None, None)]):
        argv = case.argv(configs, out) + (list(case.resume) if k else [])
        p = _cli(argv, out.parent, kill=None if point is None else f"{point}:{n}", trace=trace, env=case.env)
        procs.append(p)
        reported += [ln for ln in p.stderr.splitlines() if INVALID in ln]
        if point is None:
            break
        assert p.rc == -signal.SIGKILL, (f"{case.name}: run {k + 1} was to be killed at {point}:{n} but "
                                         f"exited {p.rc}\n{p.stderr[-3000:]}")
        last = _hits(trace)[-1]
        assert last.killed and last.point == point, last
        if damaged is None and k + 1 >= case.damage_after and (recs := case.records(out)):
            damaged = recs[0]                       # a stored record, damaged on disk: never to be read
            _flip(damaged)
            bad_bytes = damaged.read_bytes()
    final = procs[-1]
    assert final.rc == ref.rc, f"{case.name}: the last re-run exited {final.rc}\n{final.stderr[-3000:]}"
    assert damaged is not None, f"{case.name}: no checked record on disk after any kill"
    assert len(reported) == 1 and str(damaged) in reported[0], reported       # reported once, by name
    assert not damaged.is_file() or damaged.read_bytes() != bad_bytes          # recomputed (or done with)
    _assert_same(ref_results, _results(out))
    kills = [h for h in _hits(trace) if h.killed]
    assert len(kills) == len(plan) >= N_KILLS
    return {"plan": [f"{p}:{n} ({Path(w).name})" for p, n, w in plan],
            "killed_at": [f"{h.point} {Path(h.where).name}" for h in kills], "damaged": damaged.name,
            "reference_s": round(ref.wall_s, 1), "chain_s": [round(p.wall_s, 1) for p in procs]}


def test_kill_hook_kills_at_the_nth_occurrence_counted_over_a_chain(tmp_path):
    """The hook itself: nothing unless set; SIGKILL at the n-th occurrence of its point in the
    process; with a trace, occurrences counted over every process tracing into it."""
    code = ("from qftjax.testhooks import kill_point\n"
            "for i in range(3):\n    kill_point('write-tmp', f'f{i}')\nprint('end')")

    def run(**env):
        return subprocess.run([sys.executable, "-c", code], env={**ENV, **env}, capture_output=True, text=True,
                              timeout=120)
    assert run().stdout == "end\n"
    assert run(**{KILL_AT: "json-tmp:1"}).stdout == "end\n"                      # another point: not reached
    r = run(**{KILL_AT: "write-tmp:2"})
    assert r.returncode == -signal.SIGKILL and r.stdout == ""
    trace = tmp_path / "trace"
    r = run(**{KILL_AT: "write-tmp:2", KILL_TRACE: str(trace)})
    assert r.returncode == -signal.SIGKILL
    assert [(h.where, h.killed) for h in _hits(trace)] == [("f0", False), ("f1", True)]
    r = run(**{KILL_AT: "write-tmp:3", KILL_TRACE: str(trace)})             # the chain's third: this one's first
    assert r.returncode == -signal.SIGKILL and [(h.where, h.killed) for h in _hits(trace)][2:] == [("f0", True)]
    r = run(**{KILL_TRACE: str(trace)})
    assert r.stdout == "end\n" and len(_hits(trace)) == 6 and len({h.pid for h in _hits(trace)}) == 3


ORDER = ("tune", "design", "certify", "sweep", "run")     # the longest first


@pytest.fixture(scope="module")
def chains(request, configs, tmp_path_factory):
    """The reference and the kill chain of each command this session runs, two commands at a
    time (each chain is one process after another; two chains keep two cores busy), the longest
    first: {command: future of :func:`_kill_chain`'s report}."""
    from concurrent.futures import ThreadPoolExecutor
    wanted = {item.callspec.params["name"] for item in request.session.items
              if item.module is request.module and hasattr(item, "callspec")}
    pool = ThreadPoolExecutor(max_workers=2)
    futures = {name: pool.submit(_kill_chain, CASES[name], configs, tmp_path_factory.mktemp(name))
               for name in ORDER if name in wanted}
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


@pytest.mark.parametrize("name", list(CASES))
def test_sigkill_at_five_points_then_resume_equals_the_uninterrupted_run(name, chains):
    report = chains[name].result()
    print(f"\n{name}: {json.dumps(report)}")
