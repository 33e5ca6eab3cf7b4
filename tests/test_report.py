"""report.json from stage results, and report.html as a person sees it (headless Chromium): every
image decodes, the page fetches nothing from the network."""
import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

from experiments.pipeline.run import RunRequest
from experiments.report import PAPER, build_report, write_html
from experiments.report.html import render
from tests import _browser


class FakeRun:
    """What build_report reads of a run: study, request, overrides, results, status, provenance."""

    def __init__(self, results):
        from sims.study import load_study
        self.study = load_study("paper")
        self.request = RunRequest(quick=True)
        self.overrides = ["tuning.steps = 2"]
        self.results = results
        self.summary_status = {"design": {"status": "completed", "wall_time_s": 1.0},
                               "certify": {"status": "failed", "error": "RuntimeError: boom"}}
        self.provenance = {"git": {"revision": "abc"}}


def _results():
    m = lambda att, pos, norm: {"n_samples": 5, "n_ok": 5, "att_aad_deg": att, "pos_aad_m": pos,  # noqa: E731
                                "pos_aad_norm_m": norm}
    return {
        "design": {"controller": {"num": [0.3, 1.2, 1.4], "den": [1.0, 0.0]}, "prefilter": {"num": [1.0], "den": [1.0, 1.0]},
                   "hf_gain": 0.3, "tuned": True},
        "verify": {"passed": True, "exports": ["controller_sos.json"]},
        "simulate_square": {"cases": {"wind": {"qft_fuzzy": m([0.4, 0.6], [0.3, 0.5, 0.1], 0.7),
                                               "arducopter": m([1.0, 1.4], [0.9, 1.2, 0.3], 1.6)}}},
        "simulate_disturbance": {"cases": {
            "gimbal": {"qft_fuzzy": {"att_peak_deg": [1.0, 18.5], "recovery_time_s": {"mean": 0.8, "max": 0.9}},
                       "arducopter": {"att_peak_deg": [2.0, 25.0], "recovery_time_s": {"mean": 1.4, "max": 2.0}}}}},
        "certify": {"certified": False, "n_samples": 48, "n_failures": 3, "violation_upper_bound": 0.4,
                    "statement": "not certified", "failures_per_requirement": {"square": 3}},
    }


def test_report_json_fields_are_the_stage_numbers():
    rep = build_report(FakeRun(_results()))
    pc = rep["paper_comparison"]
    assert pc["attitude_aad_deg"]["qft"] == pytest.approx(0.5)
    assert pc["attitude_aad_deg"]["arducopter"] == pytest.approx(1.2)
    assert pc["position_aad_m"]["qft"] == pytest.approx(0.3)
    assert pc["position_aad_m"]["arducopter"] == pytest.approx(0.8)
    assert pc["position_aad_m"]["paper_qft"] == PAPER["position_aad_m"]["qft"] == 0.66
    assert pc["attitude_aad_deg"]["paper_arducopter"] == 1.28
    assert rep["position_reduction_percent"] == pytest.approx(100 * (1 - 0.3 / 0.8))
    assert rep["paper_position_reduction_percent"] == pytest.approx(100 * (1 - 0.66 / 1.05))
    assert rep["disturbance"]["peak_deg"] == pytest.approx(18.5)
    assert rep["disturbance"]["recovery_s"] == pytest.approx(0.8)
    assert rep["design"]["passed"] is True
    assert rep["certificate"] == {**rep["certificate"], "certified": False, "n_samples": 48,
                                  "violation_upper_bound": 0.4}
    assert rep["config"]["reconstructed"] is True and "reconstruction" in rep["config"]["note"]
    json.dumps(rep, allow_nan=False)                     # standard JSON


def test_report_of_a_run_without_flights_has_nulls_not_errors():
    rep = build_report(FakeRun({"design": {}, "verify": {"passed": False}}))
    assert rep["paper_comparison"]["position_aad_m"]["qft"] is None
    assert rep["position_reduction_percent"] is None and rep["certificate"] is None
    assert rep["design"]["passed"] is False


def test_a_failed_stage_is_the_headline_and_its_sections_say_failed():
    """The first element of the page and its title name the failed stage, why and the fix; the
    sections fed by the failed stage (and by the stages skipped after it) say so, not 'not run'."""
    run = FakeRun({"design": _results()["design"], "verify": {"passed": True}})
    run.summary_status = {
        "design": {"status": "completed"}, "verify": {"status": "completed"},
        "tune": {"status": "failed", "error": "MissingPackageError: the store needs 'pyarrow'",
                 "fix": "install the missing package: python -m pip install pyarrow"},
        "simulate_square": {"status": "skipped", "note": "stage tune failed"},
        "certify": {"status": "skipped", "note": "stage tune failed"}}
    rep = build_report(run)
    assert rep["failure"] == ("Stage tune FAILED: MissingPackageError: the store needs 'pyarrow'. "
                              "Fix: install the missing package: python -m pip install pyarrow.")
    assert "certificate skipped (stage certify): stage tune failed" in rep["headline"]
    page, _ = render(rep, Path("/nonexistent"))
    body = page[page.index("<body>") + len("<body>"):].lstrip()
    assert body.startswith('<div class="failed" id="failure"><b>Stage tune FAILED: MissingPackageError')
    assert "<title>FAILED: " in page
    tuning = page[page.index("<h2>Joint tuning (test flights)</h2>"):]
    assert tuning.startswith("<h2>Joint tuning (test flights)</h2><p class=failed>failed (stage tune): MissingPackageError")
    cert = page[page.index("<h2>Certificate</h2>"):]
    assert cert.startswith("<h2>Certificate</h2><p class=failed>skipped (stage certify): stage tune failed")
    comp = page[page.index("<h2>Against the paper</h2>"):]
    assert comp.startswith("<h2>Against the paper</h2><p class=failed>skipped (stage simulate_square)")
    assert "Training and validation loss: failed (stage tune)" in page        # its figures too
    # a run where nothing failed has no failure banner
    ok = build_report(FakeRun(_results()))
    ok_run = FakeRun(_results())
    ok_run.summary_status = {"design": {"status": "completed"}}
    assert build_report(ok_run)["failure"] is None and ok["failure"].startswith("Stage certify FAILED")
    assert 'id="failure"' not in render(build_report(ok_run), Path("/nonexistent"))[0]


def _png(path: Path, seed: int):
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(4, 3))
    fig.subplots().plot(np.random.default_rng(seed).normal(size=20))
    fig.savefig(path, dpi=60)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    for i, f in enumerate(("design/nichols.png", "design/bode_envelopes.png", "simulate_square/wind_trajectory_xy.png",
                           "certify/histograms.png")):
        _png(d / f, i)
    rep = build_report(FakeRun(_results()))
    used = write_html(rep, d, d / "report.html")
    return d, used, _browser.load(d / "report.html")


def test_report_html_embeds_every_figure_and_decodes_them(rendered):
    d, used, page = rendered
    assert len(used) == 4
    assert page["body"].get("data-loaded") == "1", page["dom"][:500]
    assert page["body"].get("data-images") == "4/4"
    html = (d / "report.html").read_text()
    assert "src=\"data:image/png;base64," in html and "http://" not in html and "https://" not in html
    assert "0.66" in page["dom"] and "1.28" in page["dom"]         # the paper's numbers beside ours
    assert "RuntimeError: boom" in page["dom"]                     # the failed stage and why


def test_report_html_makes_no_network_request(rendered):
    _, _, page = rendered
    assert page["body"].get("data-requests") == "0"
    assert page["requests"] == []


def test_report_html_screenshot_is_a_rendered_page(rendered):
    import matplotlib.image as mpimg
    _, _, page = rendered
    img = mpimg.imread(page["screenshot"])
    assert img.shape[0] > 500 and img.shape[1] > 500
    assert float(np.std(img[..., :3])) > 0.05                     # not a blank page


def test_browser_check_catches_a_page_that_fetches(tmp_path):
    """The negative control: a page without our CSP that loads a remote image is caught."""
    page = tmp_path / "bad.html"
    page.write_text('<!DOCTYPE html><html><head><script>window.addEventListener("load",function(){'
                    'document.body.setAttribute("data-loaded","1")})</script></head><body>'
                    '<img src="http://127.0.0.1:9/remote.png"></body></html>')
    out = _browser.load(page, 400, 300)
    assert any("127.0.0.1:9/remote.png" in u for u in out["requests"])


def test_report_csp_forbids_fetches():
    page, _ = render(build_report(FakeRun({})), Path("/nonexistent"))
    assert "default-src 'none'" in page and "img-src data:" in page
