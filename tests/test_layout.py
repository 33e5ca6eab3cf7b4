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


# ------------------------------------------------------------ private names stay in their module
# Cross-module uses of an underscore name (``from a.b import _x`` or ``a.b._x`` through an
# imported module) of the project's own modules, as "importer -> module.name". This list names
# each one left and must only shrink: a new one fails, and so does an entry that no longer occurs
# (delete it). A name another module needs is made public where it belongs instead.
PRIVATE_IMPORTS_ALLOWED: frozenset[str] = frozenset()


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _module_of(path: pathlib.Path, root: pathlib.Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(dotted: str, root: pathlib.Path) -> bool:
    p = root.joinpath(*dotted.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def _dotted_name(node):
    """``a.b.c`` of a chain of attributes on a name, else None."""
    names = []
    while isinstance(node, ast.Attribute):
        names.append(node.attr)
        node = node.value
    return ".".join([node.id, *reversed(names)]) if isinstance(node, ast.Name) else None


def private_imports(path: pathlib.Path, root: pathlib.Path = ROOT) -> set:
    """Every "importer -> module.name" of ``path``: an underscore name (dunders aside) of another
    project module, imported (``from m import _x``, ``import m._x``) or read as an attribute of a
    module bound by an import (``import m as a; a._x``, ``from p import m; m._x``)."""
    me = _module_of(path, root)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    tree = ast.parse(path.read_text(), str(path))
    modules, found = {}, set()          # local name -> the project module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] not in LAYERS:
                    continue
                parts = a.name.split(".")
                for i, part in enumerate(parts[1:], 1):
                    if _private(part):
                        found.add(f"{me} -> {'.'.join(parts[:i])}.{part}")
                        break
                if a.asname:
                    modules[a.asname] = a.name
                else:
                    modules[parts[0]] = parts[0]
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            if mod.split(".")[0] not in LAYERS:
                continue
            for a in node.names:
                if _private(a.name) and mod != me:
                    found.add(f"{me} -> {mod}.{a.name}")
                if _is_module(f"{mod}.{a.name}", root):
                    modules[a.asname or a.name] = f"{mod}.{a.name}"
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _private(node.attr):
            dotted = _dotted_name(node.value)
            if dotted is None:
                continue
            head, _, rest = dotted.partition(".")
            if head not in modules:
                continue
            mod = modules[head] + ("." + rest if rest else "")
            if mod != me and _is_module(mod, root):
                found.add(f"{me} -> {mod}.{node.attr}")
    return found


def cross_module_private_imports(root: pathlib.Path = ROOT) -> set:
    return {hit for layer in LAYERS for path in sorted((root / layer).rglob("*.py"))
            for hit in private_imports(path, root)}


def test_no_new_cross_module_private_imports():
    found = cross_module_private_imports()
    new, gone = sorted(found - PRIVATE_IMPORTS_ALLOWED), sorted(PRIVATE_IMPORTS_ALLOWED - found)
    assert not new, ("underscore names used across modules (make the name public where it "
                     "belongs):\n" + "\n".join(new))
    assert not gone, ("no longer used across modules, delete from PRIVATE_IMPORTS_ALLOWED:\n"
                      + "\n".join(gone))


def test_private_import_scanner_sees_every_form(tmp_path):
    for rel in ("qftjax/__init__.py", "qftjax/a.py", "qftjax/sub/__init__.py", "qftjax/sub/b.py",
                "sims/__init__.py"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("")
    (tmp_path / "sims" / "c.py").write_text(
        "import numpy as np\nimport qftjax.sub.b\nimport qftjax.a as qa\nfrom qftjax import sub\n"
        "from qftjax.sub import b as bb\nfrom qftjax.a import _one, public, __version__\n"
        "def f(x):\n    from qftjax.sub.b import _two\n    return (qa._three, qftjax.sub.b._four, sub._five,\n"
        "            bb._six, x._not_a_module, np._numpy, qa.__name__)\n")
    (tmp_path / "qftjax" / "sub" / "b.py").write_text("from .b import _own\nfrom ..a import _rel\n")
    assert cross_module_private_imports(tmp_path) == {
        "sims.c -> qftjax.a._one", "sims.c -> qftjax.sub.b._two", "sims.c -> qftjax.a._three",
        "sims.c -> qftjax.sub.b._four", "sims.c -> qftjax.sub._five", "sims.c -> qftjax.sub.b._six",
        "qftjax.sub.b -> qftjax.a._rel"}


# ------------------------------------------------------- commands are adapters over the pipeline
# A module of experiments/commands parses its arguments and calls experiments.pipeline (or the
# library); what two commands share lives there, never in another command module.
COMMANDS = "experiments.commands"


def command_imports(root: pathlib.Path = ROOT) -> set:
    """Every "importer -> imported" where a module of experiments/commands imports another module
    of experiments/commands (``import``, ``from ... import``, relative or absolute, the package's
    ``__init__`` aside)."""
    found = set()
    for path in sorted((root / "experiments" / "commands").rglob("*.py")):
        me = _module_of(path, root)
        package = me if path.name == "__init__.py" else me.rpartition(".")[0]
        targets = []
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets += [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
                mod = ".".join(base + ([node.module] if node.module else []))
                targets.append(mod)
                targets += [f"{mod}.{a.name}" for a in node.names if _is_module(f"{mod}.{a.name}", root)]
        for t in targets:
            if t.startswith(COMMANDS + ".") and t.split(".")[:3] != me.split(".")[:3]:
                found.add(f"{me} -> {'.'.join(t.split('.')[:3])}")
    return found


def test_no_command_module_imports_another_command_module():
    found = sorted(command_imports())
    assert not found, ("a command module imports another command module (move what they share to "
                       "experiments.pipeline):\n" + "\n".join(found))


def test_command_import_checker_sees_every_form(tmp_path):
    cmds = tmp_path / "experiments" / "commands"
    cmds.mkdir(parents=True)
    for rel in ("experiments/__init__.py", "experiments/commands/__init__.py", "experiments/pipeline.py"):
        (tmp_path / rel).write_text("")
    (cmds / "a.py").write_text("from experiments.pipeline import x\nfrom . import a\n")
    (cmds / "b.py").write_text("def f():\n    from experiments.commands.a import _y\n")
    (cmds / "c.py").write_text("import experiments.commands.a as aa\nfrom experiments.commands import b\n")
    (cmds / "d.py").write_text("from . import c\nfrom .b import f\n")
    assert command_imports(tmp_path) == {
        "experiments.commands.b -> experiments.commands.a", "experiments.commands.c -> experiments.commands.a",
        "experiments.commands.c -> experiments.commands.b", "experiments.commands.d -> experiments.commands.c",
        "experiments.commands.d -> experiments.commands.b"}
