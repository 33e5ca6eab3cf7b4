"""qftjax run: stages are written atomically, a re-run resumes after an interruption, a failing
stage keeps what finished and says why; the real stages on a SISO problem (no flight stages)."""
import base64
import json
import re

import experiments.pipeline.run as run_cmd
from _plots import assert_png_drawn
from experiments.cli import main

from test_cli_design import SMALL


def _fake_stages(calls, interrupt, fail=None):
    def first(run, tmp):
        calls.append("first")
        (tmp / "a.txt").write_text("done")
        return {"value": 1}

    def second(run, tmp):
        calls.append("second")
        assert run.results["first"]["value"] == 1
        (tmp / "partial.txt").write_text("half")
        if interrupt["on"]:
            raise KeyboardInterrupt
        if fail:
            raise RuntimeError(fail)
        return {"value": 2}

    def report(run, tmp):
        calls.append("report")
        (tmp / "report.json").write_text(json.dumps({"seen": sorted(run.results)}))
        return {}
    return lambda: [("first", first, False), ("second", second, False), ("report", report, False)]


def test_interrupted_run_resumes_without_redoing_completed_stages(tmp_path, monkeypatch):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    calls, interrupt = [], {"on": True}
    monkeypatch.setattr(run_cmd, "stages", _fake_stages(calls, interrupt))
    out = tmp_path / "run"
    assert main(["run", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 130
    assert (out / "first" / "a.txt").exists() and not (out / "second").exists()
    interrupt["on"] = False
    assert main(["run", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 0
    assert calls == ["first", "second", "second", "report"]
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["stages"]) == {"first", "second", "report"}
    assert summary["stage_status"]["first"]["reused"] is True
    # a changed config invalidates the completed stages
    cfg.write_text(SMALL.replace("n_random = 20", "n_random = 21"))
    assert main(["run", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 0
    assert calls == ["first", "second", "second", "report", "first", "second", "report"]


def test_failing_stage_keeps_finished_work_and_says_why(tmp_path, monkeypatch, capsys):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    calls = []
    monkeypatch.setattr(run_cmd, "stages", _fake_stages(calls, {"on": False}, fail="solver diverged"))
    out = tmp_path / "run"
    assert main(["run", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed_stage"] == "second"
    assert summary["stage_status"]["second"]["status"] == "failed"
    assert "RuntimeError: solver diverged" in summary["stage_status"]["second"]["error"]
    assert (out / "first" / "a.txt").exists() and not (out / "second").exists()
    assert json.loads((out / "report" / "report.json").read_text()) == {"seen": ["first"]}
    printed = capsys.readouterr().out
    assert "[2/3 second] FAILED: RuntimeError: solver diverged" in printed
    last = printed.strip().splitlines()[-1]              # the summary line names stage, why and fix
    assert last.startswith("run complete: Stage second FAILED: RuntimeError: solver diverged. Fix: an internal "
                           "error: the traceback is in summary.json (stage_status.second.traceback)"), last
    assert summary["stage_status"]["second"]["fix"].startswith("an internal error")


def test_failing_stage_for_a_missing_package_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    from qftjax.optional import import_optional
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)

    def needs_package(run, tmp):
        import_optional("qftjax_absent_package", "the second stage's store")
    monkeypatch.setattr(run_cmd, "stages", lambda: [("second", needs_package, False)])
    out = tmp_path / "run"
    assert main(["run", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 1
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert ("Stage second FAILED: MissingPackageError: the second stage's store needs the Python package "
            "'qftjax_absent_package'") in last
    assert "Fix: install the missing package: python -m pip install qftjax_absent_package" in last


def test_real_stages_on_a_siso_problem_skip_the_flight_stages(tmp_path):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    out = tmp_path / "run"
    rc = main(["run", "--config", str(cfg), "--out", str(out), "--no-progress"])
    summary = json.loads((out / "summary.json").read_text())
    st = summary["stage_status"]
    assert {n for n, s in st.items() if s["status"] == "completed"} == {"design", "verify", "report"}
    assert all(st[n]["status"] == "skipped" and "SISO" in st[n]["note"] for n in run_cmd.STAGES
               if n not in ("design", "verify", "report"))
    rep = json.loads((out / "report" / "report.json").read_text())
    v = json.loads((out / "verify" / "verification.json").read_text())
    assert rep["design"]["passed"] is v["passed"] and rc == (0 if v["passed"] else 1)
    assert rep["paper_comparison"]["position_aad_m"]["qft"] is None and rep["certificate"] is None
    # the design figures are embedded: exactly the design stage's PNGs, byte for byte, each drawn
    imgs = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,([^"]+)">',
                      (out / "report" / "report.html").read_text())
    assert [name for name, _ in imgs] == ["nichols.png", "bode_envelopes.png"]   # no tracking spec: no step plot
    for name, data in imgs:
        assert base64.b64decode(data) == (out / "design" / name).read_bytes()
        assert_png_drawn(out / "design" / name)
    assert (out / "config.toml").read_text() == SMALL


def test_bad_run_options_exit_2_before_any_work(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--seed", "-3", "--out", str(out), "--no-progress"]) == 2
    assert "--seed" in capsys.readouterr().err and not out.exists()
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["run", "--out", str(f), "--no-progress"]) == 2
    # a certificate seed equal to a tuning seed is refused at load, before the design stage
    cfg = tmp_path / "clash.toml"
    from _configs import config_text
    cfg.write_text(config_text("paper", {"certify.seed": 4242, "tuning.seeds.test": 4242}))
    assert main(["run", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "certify.seed" in err and "tuning.seeds.test" in err and not out.exists()


def test_rerun_reuses_stages_whose_results_are_not_plain_json(tmp_path, monkeypatch):
    """A stage returning numpy scalars or inf: the next stage's key must be the same when the
    result is read back from disk, so a re-run reuses every stage."""
    import numpy as np
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    calls = []

    def first(run, tmp):
        calls.append("first")
        return {"x": np.float64(1.5), "y": float("inf"), "z": (1, 2)}

    def second(run, tmp):
        calls.append("second")
        return {"seen": run.results["first"]}
    monkeypatch.setattr(run_cmd, "stages", lambda: [("first", first, False), ("second", second, False)])
    out = tmp_path / "run"
    assert main(["run", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 0
    assert main(["run", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 0
    assert calls == ["first", "second"]
    assert json.loads((out / "summary.json").read_text())["stages"]["second"]["seen"] == {"x": 1.5, "y": None, "z": [1, 2]}
