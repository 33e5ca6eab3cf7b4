"""Start-up time of the ``qftjax`` front door: ``--help``, ``config list``, ``config show paper``,
``config check paper`` and ``config check <path of sims/configs/paper.toml>``, each run in a fresh
Python process (median of ``repeats`` wall times), against ``python -c "import jax"`` timed the
same way in the same run (the baseline: the cost the light commands no longer pay). Every one of
them imports no JAX (the target is 0.5 s each): ``config check`` validates the whole study in
NumPy (:func:`sims.study.check_study`), building no JAX object.

JSON: per command its median, min and all wall times (s), whether JAX was imported (checked in a
separate fresh process), the ratio of its median to the baseline's and to ``--help``'s (the
interpreter + CLI start-up every command pays, measured in the same run), and ``met`` (median <=
``TARGET_S`` and no JAX, for every light command).
"""
from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from importlib import resources

NAME = "cli_startup"

TARGET_S = 0.5
COMMANDS = {
    "help": ["--help"],
    "config_list": ["config", "list"],
    "config_show": ["config", "show", "paper"],
    "config_check": ["config", "check", "paper"],
    "config_check_file": ["config", "check", str(resources.files("sims.configs").joinpath("paper.toml"))],
}
LIGHT = ("help", "config_list", "config_show", "config_check", "config_check_file")      # must not import JAX

_CLI = "import sys; from experiments.cli import main; sys.exit(main(sys.argv[1:]))"
_PROBE = ("import sys, contextlib, io\nfrom experiments.cli import main\n"
          "with contextlib.redirect_stdout(io.StringIO()):\n"
          "    try:\n        rc = main(sys.argv[1:])\n    except SystemExit as e:\n        rc = e.code\n"
          "print(int(rc or 0), 'jax' in sys.modules)\n")


def _wall(argv: list[str], repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = subprocess.run(argv, capture_output=True, env=os.environ.copy())
        times.append(time.perf_counter() - t0)
        if r.returncode != 0:
            raise RuntimeError(f"{argv} exited {r.returncode}: {r.stderr.decode()[-500:]}")
    return times


def _imports_jax(args: list[str]) -> bool:
    r = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True, text=True, check=True)
    return r.stdout.split()[-1] == "True"


def run(quick: bool = False, repeats: int | None = None) -> dict:
    n = repeats or (3 if quick else 5)
    base = _wall([sys.executable, "-c", "import jax"], n)
    b = statistics.median(base)
    commands = {}
    for name, args in COMMANDS.items():
        t = _wall([sys.executable, "-c", _CLI, *args], n)
        m = statistics.median(t)
        commands[name] = {"argv": ["qftjax", *args], "median_s": m, "min_s": min(t), "times_s": t,
                          "imports_jax": _imports_jax(args), "ratio_to_import_jax": m / b}
    for v in commands.values():
        v["ratio_to_help"] = v["median_s"] / commands["help"]["median_s"]
    met = all(commands[k]["median_s"] <= TARGET_S and not commands[k]["imports_jax"] for k in LIGHT)
    summary = ", ".join(f"{k} {v['median_s']:.2f} s" for k, v in commands.items())
    return {
        "repeats": n, "target_s": TARGET_S, "light_commands": list(LIGHT), "met": met,
        "baseline": {"argv": [sys.executable, "-c", "import jax"], "median_s": b, "min_s": min(base),
                     "times_s": base},
        "commands": commands, "python": sys.version.split()[0], "cpu_count": os.cpu_count(),
        "summary": f"{summary}; import jax {b:.2f} s (median of {n}, fresh processes)",
    }
