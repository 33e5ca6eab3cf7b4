"""The CLI's front door is light: ``qftjax --help``, ``config list``, ``config show`` and ``config
check`` import no JAX (command modules import nothing heavy at module level; the CLI sets up
64-bit JAX only for a command that computes; ``config check`` validates every section in NumPy).
Start-up times are the ``cli_startup`` benchmark's to report, not asserted here."""
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]     # config check's relative paths: the repository's

_PROBE = """
import sys, contextlib, io
from experiments.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        rc = main(sys.argv[1:])
    except SystemExit as e:
        rc = e.code
heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'matplotlib'))
sys.stderr.write(out.getvalue())
print(repr((int(rc or 0), 'jax' in sys.modules, heavy)))
"""


def _probe(*args):
    r = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True, text=True,
                       timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    rc, jax_imported, heavy = eval(r.stdout.strip().splitlines()[-1])
    return rc, jax_imported, heavy, r.stderr


@pytest.mark.parametrize("args, expect", [
    (("--help",), "config"),
    (("config", "list"), "paper\n"),
    (("config", "show", "paper"), "[vehicle]"),
])
def test_light_commands_import_no_jax(args, expect):
    rc, jax_imported, _, out = _probe(*args)
    assert rc == 0, out
    assert expect in out, out
    assert not jax_imported, f"qftjax {' '.join(args)} imported jax"


@pytest.mark.parametrize("target", ["paper", "sims/configs/paper.toml", "sims/configs/paper_input_disturbance.toml",
                                    "textbook_integrator", "textbook_lightly_damped", "textbook_wide_gain"])
def test_config_check_imports_neither_jax_nor_matplotlib(target):
    """The whole study validated (every section, the tool sections too) without JAX or
    matplotlib: neither is in ``sys.modules`` when the command has run."""
    rc, jax_imported, heavy, out = _probe("config", "check", target)
    assert rc == 0, out
    assert out.startswith(f"{target}: OK ("), out
    assert not jax_imported and heavy == [], heavy


PAPER_CHECK = ("sims/configs/paper.toml: OK (paper-pitch: 4 specs, 9 design frequencies, plant derived from "
               "[vehicle], pitch axis, parameters ['iyy', 'tau_m'], loop 400 Hz, sha256 1b4dbbbb1f98)\n")


def test_config_check_of_paper_toml_in_a_fresh_process():
    """``qftjax config check sims/configs/paper.toml`` as the entry point runs it: the one OK line,
    exit 0, and at exit neither jax nor matplotlib was imported."""
    code = ("import sys\nfrom experiments.cli import main\nrc = main(sys.argv[1:])\n"
            "assert 'jax' not in sys.modules and 'matplotlib' not in sys.modules, sorted(sys.modules)\n"
            "sys.exit(rc)\n")
    r = subprocess.run([sys.executable, "-c", code, "config", "check", "sims/configs/paper.toml"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout == PAPER_CHECK and r.stderr == ""


def test_config_check_refusal_imports_no_jax(tmp_path):
    """A refused file: exit 2, the one-line message, and still no JAX."""
    from qftjax.config import shipped_config_text
    from sims.configs import STUDY_PRESETS
    f = tmp_path / "bad.toml"
    f.write_text(shipped_config_text("paper", STUDY_PRESETS).replace('turbulence = "light"', 'turbulence = "x"'))
    rc, jax_imported, heavy, out = _probe("config", "check", str(f))
    assert rc == 2
    assert not jax_imported and heavy == [], heavy


def test_config_modules_import_no_jax():
    """The config layer (every section's typed value, the validators, the study loader) imports
    neither JAX nor matplotlib; the modules that fly them re-export these names."""
    mods = ["qftjax.config.validate", "qftjax.spec_records", "qftjax.plants", "qftjax.fuzzy_rules",
            "qftjax.templates", "qftjax.linear.timeresp", "sims.study", "sims.sim_config",
            "sims.navigation_config", "sims.sensor_config", "sims.environment.wind_config",
            "sims.controllers.arducopter_config", "sims.controllers.attitude_config",
            "sims.controllers.fuzzy_config", "sims.scenario_settings", "sims.scurve_plan",
            "sims.vehicle.vehicle_config", "sims.vehicle.axis_model", "sims.montecarlo.config",
            "optimize.joint.config"]
    code = ("import importlib, sys\n"
            f"for m in {mods!r}:\n    importlib.import_module(m)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'matplotlib', 'scipy')))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "[]", r.stdout


def test_command_modules_import_no_jax():
    """Building the parser (every command module imported) loads neither JAX nor the simulator,
    so the CLI's 64-bit switch comes before any JAX work a command does."""
    code = ("import sys\nfrom experiments.cli import build_parser\nbuild_parser()\n"
            "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'matplotlib', 'scipy')"
            " or m in ('sims.study', 'qftjax.config.problem', 'optimize.joint.run'))\n"
            "print(heavy)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "[]", r.stdout
