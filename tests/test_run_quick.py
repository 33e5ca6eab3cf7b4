"""The main job end to end: ``qftjax run --quick`` on the shipped paper config runs every stage
(design, verify, tune, the four scenarios, certify, report), writes report.json with the fields
tools read and a report.html that a headless browser renders with every image and no network
request; a re-run resumes (every stage kept). The kill-and-resume test is slow."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments.pipeline.run import STAGES
from tests import _browser

ENV = {**os.environ, "JAX_PLATFORMS": "cpu"}
ROOT = Path(__file__).resolve().parents[1]


def _run(out: Path, *extra, timeout=3000):
    return subprocess.run([sys.executable, "-m", "experiments.cli", "run", "--quick", "--out", str(out),
                           "--no-progress", *extra], cwd=ROOT, env=ENV, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick") / "run"
    return out, _run(out)


def _strip_times(o):
    if isinstance(o, dict):
        return {k: _strip_times(v) for k, v in o.items() if "wall_time" not in k and k not in ("stages", "provenance")}
    if isinstance(o, list):
        return [_strip_times(v) for v in o]
    return o


@pytest.mark.slow
def test_quick_run_completes_every_stage(quick_run):
    out, r = quick_run
    summary = json.loads((out / "summary.json").read_text())
    assert r.returncode == (0 if summary["passed"] else 1), r.stdout[-3000:] + r.stderr[-3000:]
    assert summary["failed_stage"] is None, summary["stage_status"]
    assert [n for n in STAGES if summary["stage_status"][n]["status"] == "completed"] == list(STAGES)
    assert "expected about" in r.stdout.splitlines()[0]
    for name in STAGES:
        assert (out / name / "stage.json").is_file()
    assert summary["quick"] is True and summary["overrides"]
    # what the process compiled (or loaded from the persistent cache), in all and per stage
    xla = summary["xla_compilations"]
    assert set(xla) >= {"compiled", "compiled_over_1s", "compile_s", "cache_hits"}
    assert xla["compiled"] + xla["cache_hits"] > 0
    assert sum(summary["stage_status"][n]["xla_compilations"]["compiled"] for n in STAGES) <= xla["compiled"]


@pytest.mark.slow
def test_report_json_fields_for_tools(quick_run):
    out, _ = quick_run
    rep = json.loads((out / "report" / "report.json").read_text())
    pc = rep["paper_comparison"]
    sq = json.loads((out / "simulate_square" / "summary.json").read_text())
    case = next(iter(sq["cases"].values()))
    # with navigation the position headline is the estimate's AAD (what a flight log records), the
    # true position's AAD and the navigation floor beside it
    assert pc["position_aad_m"]["measure"] == "estimate"
    for key, stage_key in (("attitude_aad_deg", "att_aad_deg"), ("position_aad_m", "pos_aad_est_m")):
        assert set(pc[key]) >= {"qft", "arducopter", "paper_qft", "paper_arducopter"}
        for ours, stack in (("qft", "qft_fuzzy"), ("arducopter", "arducopter")):   # the square stage's numbers
            assert pc[key][ours] == pytest.approx(float(np.mean(case[stack][stage_key])), rel=1e-12)
    for sub, stage_key in (("true_position", "pos_aad_m"), ("navigation_floor", "nav_err_aad_m")):
        for ours, stack in (("qft", "qft_fuzzy"), ("arducopter", "arducopter")):
            assert pc["position_aad_m"][sub][ours] == pytest.approx(float(np.mean(case[stack][stage_key])), rel=1e-12)
    assert (pc["attitude_aad_deg"]["paper_qft"], pc["attitude_aad_deg"]["paper_arducopter"]) == (0.51, 1.28)
    assert (pc["position_aad_m"]["paper_qft"], pc["position_aad_m"]["paper_arducopter"]) == (0.66, 1.05)
    q, a = pc["position_aad_m"]["qft"], pc["position_aad_m"]["arducopter"]
    assert rep["position_reduction_percent"] == pytest.approx(100 * (1 - q / a))
    dist = json.loads((out / "simulate_disturbance" / "summary.json").read_text())["cases"]["gimbal"]["qft_fuzzy"]
    assert rep["disturbance"]["case"] == "gimbal"                                  # the disturbance stage's numbers
    assert rep["disturbance"]["peak_deg"] == pytest.approx(max(dist["att_peak_deg"]), rel=1e-12)
    assert rep["disturbance"]["recovery_s"] is not None
    assert rep["disturbance"]["recovery_s"] == pytest.approx(dist["recovery_time_s"]["mean"], rel=1e-12)
    assert isinstance(rep["design"]["passed"], bool)
    c = rep["certificate"]
    assert isinstance(c["certified"], bool) and c["n_samples"] == 48 and 0 < c["violation_upper_bound"] <= 1
    assert not c["certified"]                  # 48 samples cannot certify eps = 0.01, beta = 1e-6
    assert rep["config"]["reconstructed"] is True and rep["config"]["quick"] is True
    # the numbers are the stages' numbers
    assert q == pytest.approx(sum(case["qft_fuzzy"]["pos_aad_est_m"]) / 3)
    cert = json.loads((out / "certify" / "certificate.json").read_text())
    assert c["violation_upper_bound"] == pytest.approx(cert["violation_upper_bound"])


@pytest.mark.slow
def test_report_html_as_a_person_sees_it(quick_run):
    out, _ = quick_run
    page = _browser.load(out / "report" / "report.html")
    n_ok, n = map(int, page["body"]["data-images"].split("/"))
    assert n >= 10 and n_ok == n
    assert page["body"]["data-requests"] == "0" and page["requests"] == []
    assert "0.51" in page["dom"] and "1.28" in page["dom"] and "NOT certified" in page["dom"]


@pytest.mark.slow
def test_rerun_resumes_every_stage(quick_run):
    """The re-run reuses every stage (summary.json says so per stage) and runs none: no stage
    directory is written again."""
    out, _ = quick_run
    before = json.loads((out / "report" / "report.json").read_text())
    stage_files = {n: ((out / n / "stage.json").read_bytes(), (out / n / "stage.json").stat().st_mtime_ns)
                   for n in STAGES}
    r = _run(out, timeout=900)
    assert r.stdout.count("] already complete") == len(STAGES), r.stdout[-2000:]
    assert " running ..." not in r.stdout, r.stdout[-2000:]
    status = json.loads((out / "summary.json").read_text())["stage_status"]
    assert [n for n in STAGES if status[n]["status"] == "completed" and status[n].get("reused") is True] == list(STAGES)
    assert {n: ((out / n / "stage.json").read_bytes(), (out / n / "stage.json").stat().st_mtime_ns)
            for n in STAGES} == stage_files
    assert json.loads((out / "report" / "report.json").read_text()) == before


@pytest.mark.slow
def test_run_killed_in_tune_then_rerun_equals_uninterrupted(quick_run, tmp_path):
    ref_out, _ = quick_run
    out = tmp_path / "run"
    # held after its first joint-tuning checkpoint by the test hook (qftjax.testhooks), so the
    # signal lands inside the tune stage
    p = subprocess.Popen([sys.executable, "-m", "experiments.cli", "run", "--quick", "--out", str(out), "--no-progress"],
                         cwd=ROOT, env=dict(ENV, QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT="60:joint"),
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 2400
    while time.time() < deadline and not list(out.glob(".work/tune-*/checkpoint.pkl")):
        time.sleep(0.2)
        assert p.poll() is None
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=600) == 143
    assert not (out / "tune").exists() and (out / "verify" / "stage.json").exists()
    r = _run(out)
    assert "resuming from" in r.stdout
    a = json.loads((out / "report" / "report.json").read_text())
    b = json.loads((ref_out / "report" / "report.json").read_text())
    assert _strip_times(a) == _strip_times(b)
