"""Architecture rules, read from the source (ast): each layer imports only the layers below it,
and importing the library changes no global state."""
import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
LAYERS = ["qftjax", "sims", "optimize", "experiments"]
ALLOWED = {"qftjax": {"qftjax"}, "sims": {"qftjax", "sims"},
           "optimize": {"qftjax", "sims", "optimize"}, "experiments": set(LAYERS)}


def _imported_packages(path: pathlib.Path):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module.split(".")[0]


@pytest.mark.parametrize("layer", LAYERS)
def test_layer_imports_only_layers_below(layer):
    bad = []
    for path in sorted((ROOT / layer).rglob("*.py")):
        if path.relative_to(ROOT).as_posix() == "qftjax/__main__.py":
            continue  # `python -m qftjax` = the CLI's entry point; no library code imports it
        for lineno, pkg in _imported_packages(path):
            if pkg in LAYERS and pkg not in ALLOWED[layer]:
                bad.append(f"{path.relative_to(ROOT)}:{lineno} imports {pkg}")
    assert not bad, "layer rule broken:\n" + "\n".join(bad)


def test_rule_checker_sees_a_violation(tmp_path):
    p = tmp_path / "m.py"
    p.write_text("def f():\n    from sims.rollout import simulate\n")
    assert (2, "sims") in list(_imported_packages(p))


def test_import_changes_no_global_state():
    code = ("import jax, matplotlib; b = matplotlib.get_backend(); import qftjax, qftjax.nichols, "
            "qftjax.verify, qftjax.bounds, qftjax.fuzzy, sims.rollout, sims.scenarios, "
            "optimize.qft_tuner; assert not jax.config.jax_enable_x64, 'x64 switched on'; "
            "assert matplotlib.get_backend() == b, 'backend changed'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       env={"PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu", "MPLBACKEND": ""})
    assert r.returncode == 0, r.stderr[-2000:]


def _refused_in_32_bit_mode(code: str) -> str:
    """Run ``code`` in a fresh 32-bit process; it must print a refusal naming enable_x64."""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       env={"PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu"})
    assert "refused:" in r.stdout and "enable_x64" in r.stdout, r.stdout + r.stderr[-2000:]
    return r.stdout


def test_frequency_domain_work_refuses_32_bit_mode():
    _refused_in_32_bit_mode(
        "import numpy as np, qftjax\nfrom qftjax.config import load_config\n"
        "from qftjax.templates import compute_template\ncfg = load_config('textbook_integrator')\n"
        "try:\n    compute_template(cfg.plant, cfg.template_samples(), cfg.frequencies_rad_s)\n"
        "except qftjax.QFTInputError as e:\n    print('refused:', e)\n")


def test_joint_tuning_leaves_x64_to_the_caller():
    """``optimize.joint.tune_study`` switches no global state: in 32-bit mode it refuses at once,
    naming the switch (the ``qftjax`` command turns 64-bit mode on before it runs)."""
    out = _refused_in_32_bit_mode(
        "import jax, qftjax\nfrom optimize.joint import tune_study\n"
        "try:\n    tune_study(None, '/nonexistent/out')\n"
        "except qftjax.QFTInputError as e:\n    print('refused:', e)\n"
        "print('x64', jax.config.jax_enable_x64)\n")
    assert "x64 False" in out, out
