"""The persistent compilation cache of the ``qftjax`` command (:mod:`optimize.compile_cache`):
which directory it uses, that a second process loads what the first compiled (counted by
:class:`~optimize.compile_cache.CompileLog`), and a bad ``--compile-cache`` refused by name."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from optimize.compile_cache import ENV, cli_choice, default_dir


def test_choice_order(monkeypatch, tmp_path):
    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli_choice(None, False) == default_dir() == str(tmp_path / "xdg" / "qftjax" / "xla")  # on by default
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cli_choice(None, False) == str(tmp_path / "home" / ".cache" / "qftjax" / "xla")
    assert cli_choice("given", False) == "given"
    assert cli_choice("given", True) is None
    monkeypatch.setenv(ENV, str(tmp_path / "env"))
    assert cli_choice(None, False) == str(tmp_path / "env")
    assert cli_choice("given", False) == "given"
    for off in ("off", "OFF", "0", "", "none"):
        monkeypatch.setenv(ENV, off)
        assert cli_choice(None, False) is None


_PROGRAM = textwrap.dedent("""
    import json, sys
    from optimize.compile_cache import CompileLog, enable
    enable(sys.argv[1])
    import jax, jax.numpy as jnp
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)   # cache even a fast compile
    log = CompileLog()
    @jax.jit
    def f(x):
        for _ in range(60):
            x = jnp.tanh(x @ x.T) + 0.5 * x
        return x
    f(jnp.ones((32, 32))).block_until_ready()
    print(json.dumps(log.counts()))
""")


def _counts(cache) -> dict:
    env = {k: v for k, v in os.environ.items() if k != ENV}
    out = subprocess.run([sys.executable, "-c", _PROGRAM, str(cache)], capture_output=True, text=True,
                         env=env, timeout=300, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_second_process_loads_what_the_first_compiled(tmp_path):
    first = _counts(tmp_path / "cache")
    second = _counts(tmp_path / "cache")
    assert first["compiled"] >= 1 and first["cache_hits"] == 0
    assert second["cache_hits"] >= 1                   # f (and the small programs) come from the cache
    assert second["compiled"] < first["compiled"]
    assert any((tmp_path / "cache").iterdir())


def test_unusable_compile_cache_is_refused_by_name(tmp_path, capsys):
    from experiments.cli import main
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    code = main(["certify", "--config", "paper", "--out", str(tmp_path / "out"),
                 "--compile-cache", str(blocker / "cache")])
    err = capsys.readouterr().err
    assert code == 2
    assert "--compile-cache" in err and str(blocker / "cache") in err
    assert not (tmp_path / "out").exists()


def _env_without_cache(tmp_path) -> dict:
    env = {k: v for k, v in os.environ.items() if k != ENV}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    return env


def test_doctor_reports_the_default_cache(tmp_path):
    r = subprocess.run([sys.executable, "-m", "experiments.cli", "doctor", "--json"], capture_output=True,
                       text=True, env=_env_without_cache(tmp_path), timeout=300)
    checks = {c["check"]: c for c in json.loads(r.stdout)["checks"]}
    cache = checks["compile_cache"]
    assert cache["ok"] and str(tmp_path / "xdg" / "qftjax" / "xla") in cache["detail"]


@pytest.mark.slow
def test_command_uses_the_user_cache_by_default(tmp_path):
    from qftjax.config.files import shipped_config_text
    from sims.configs import STUDY_PRESETS
    f = tmp_path / "short.toml"
    f.write_text(shipped_config_text("paper", STUDY_PRESETS).replace("duration_s = 20.0", "duration_s = 1.0"))
    cmd = [sys.executable, "-m", "experiments.cli", "simulate", "--config", str(f), "--scenario", "hover",
           "--n-plants", "2", "--n-wind", "1"]
    env = _env_without_cache(tmp_path)
    r = subprocess.run(cmd + ["--out", str(tmp_path / "a")], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    cache = tmp_path / "xdg" / "qftjax" / "xla"
    assert cache.is_dir() and any(cache.iterdir())
    r = subprocess.run(cmd + ["--out", str(tmp_path / "b"), "--no-compile-cache"], capture_output=True, text=True,
                       env={**env, "XDG_CACHE_HOME": str(tmp_path / "other")}, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert not (tmp_path / "other" / "qftjax").exists()  # switched off: nothing written
