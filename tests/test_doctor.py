"""``qftjax doctor`` reports the installation and exits 0 when the core is usable."""
from __future__ import annotations

import json

import pytest

from experiments.cli import main
from experiments.commands import doctor


def test_doctor_reports_core_and_extras(capsys):
    assert main(["doctor", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    checks = {c["check"]: c for c in out["checks"]}
    assert out["core_usable"] is True
    assert checks["jax"]["ok"] and checks["float64"]["ok"] and checks["config"]["ok"]
    assert set(doctor.EXTRAS) | {"chromium", "compile_cache"} <= set(checks)
    assert "ray_cluster" not in checks                      # Ray is started only with --ray
    assert checks["hypothesis"]["ok"]                       # the test extra is installed here


def test_doctor_text_output_and_cache(tmp_path, capsys):
    assert main(["doctor", "--compile-cache", str(tmp_path / "cache")]) == 0
    text = capsys.readouterr().out
    assert "core usable" in text and str(tmp_path / "cache") in text and (tmp_path / "cache").is_dir()


def test_doctor_unwritable_cache_is_reported_not_fatal(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["doctor", "--json", "--compile-cache", str(blocker / "sub")]) == 0
    checks = {c["check"]: c for c in json.loads(capsys.readouterr().out)["checks"]}
    assert checks["compile_cache"]["ok"] is False


def test_doctor_core_failure_exits_1(monkeypatch, capsys):
    monkeypatch.setattr(doctor, "check_core", lambda: [doctor._ok("jax", False, "broken", core=True)])
    assert main(["doctor"]) == 1
    assert "FAIL" in capsys.readouterr().out


def test_doctor_bad_config_is_exit_2(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    from qftjax.config import shipped_config_text
    text = shipped_config_text("paper", ("sims.configs",))
    f.write_text(text.replace("[certify]", "[certify]\nexecutor = 'slurm'", 1) if "[certify]" in text
                 else text + "\n[certify]\nexecutor = 'slurm'\n")
    assert main(["doctor", "--config", str(f)]) == 2
    assert "certify.executor" in capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.slow
def test_doctor_local_ray(capsys):
    assert main(["doctor", "--json", "--ray"]) == 0
    checks = {c["check"]: c for c in json.loads(capsys.readouterr().out)["checks"]}
    assert checks["ray_cluster"]["ok"], checks["ray_cluster"]
