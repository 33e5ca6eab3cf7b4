"""qftjax run: stages are written atomically and a re-run resumes after an interruption."""
import json

import experiments.commands.run as run_cmd
from experiments.cli import main

from test_cli_design import SMALL


def test_interrupted_run_resumes_without_redoing_completed_stages(tmp_path, monkeypatch):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    calls = []
    interrupt = {"on": True}

    def first(cfg, tmp, args, results):
        calls.append("first")
        (tmp / "a.txt").write_text("done")
        return {"passed": True, "value": 1}

    def second(cfg, tmp, args, results):
        calls.append("second")
        assert results["first"]["value"] == 1
        (tmp / "partial.txt").write_text("half")
        if interrupt["on"]:
            raise KeyboardInterrupt
        return {"passed": True}

    monkeypatch.setattr(run_cmd, "stages", lambda: [("first", first), ("second", second)])
    out = tmp_path / "run"
    assert main(["run", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 130
    assert (out / "first" / "a.txt").exists() and not (out / "second").exists()
    interrupt["on"] = False
    assert main(["run", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 0
    assert calls == ["first", "second", "second"]
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["stages"]) == {"first", "second"}
    # a changed config invalidates the completed stages
    cfg.write_text(SMALL.replace("n_random = 20", "n_random = 21"))
    assert main(["run", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 0
    assert calls == ["first", "second", "second", "first", "second"]
