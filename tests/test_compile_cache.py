"""The persistent compilation cache of the ``qftjax`` command (:mod:`optimize.compile_cache`):
which directory it uses, that a second process loads what the first compiled (counted by
:class:`~optimize.compile_cache.CompileLog`), and a bad ``--compile-cache`` refused by name."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

from optimize.compile_cache import ENV, cli_choice


def test_choice_order(monkeypatch, tmp_path):
    monkeypatch.delenv(ENV, raising=False)
    assert cli_choice(None, False) is None            # opt-in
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
