"""The CLI's front door is light: ``qftjax --help``, ``config list`` and ``config show`` import
no JAX (command modules import nothing heavy at module level; the CLI sets up 64-bit JAX only
for a command that computes), and ``config check`` still validates with JAX in 64-bit mode.
Start-up times are the ``cli_startup`` benchmark's to report, not asserted here."""
import subprocess
import sys

import pytest

_PROBE = """
import sys, contextlib, io
from experiments.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        rc = main(sys.argv[1:])
    except SystemExit as e:
        rc = e.code
x64 = None
if 'jax' in sys.modules:
    import jax
    x64 = bool(jax.config.jax_enable_x64)
sys.stderr.write(out.getvalue())
print(repr((int(rc or 0), 'jax' in sys.modules, x64)))
"""


def _probe(*args):
    r = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rc, jax_imported, x64 = eval(r.stdout.strip().splitlines()[-1])
    return rc, jax_imported, x64, r.stderr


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


def test_config_check_validates_in_64_bit_mode():
    rc, jax_imported, x64, out = _probe("config", "check", "paper")
    assert rc == 0, out
    assert out.startswith("paper: OK (paper-pitch:"), out
    assert jax_imported and x64 is True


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
