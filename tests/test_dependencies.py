"""What a fresh install brings: every module of the four packages imports in this environment,
every third-party import of the source is declared in pyproject.toml (the runtime dependencies,
or an extra when the import is guarded by qftjax.optional), and a missing optional package gets
one sentence naming the feature, the package and the install command."""
import ast
import pathlib
import re
import subprocess
import sys
import tomllib

import pytest

from qftjax.optional import MissingPackageError, import_optional, install_command, require_installed

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("qftjax", "sims", "optimize", "experiments")
DIST = {"skfuzzy": "scikit-fuzzy", "jaxlib": "jax"}          # import name -> distribution name


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _declared():
    proj = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    req = lambda s: _norm(re.split(r"[<>=!~;\[ ]", s.strip(), maxsplit=1)[0])
    return ({req(s) for s in proj["dependencies"]},
            {k: {req(s) for s in v} for k, v in proj.get("optional-dependencies", {}).items()})


def _module_names():
    names = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__main__":
                continue                    # runs the CLI when imported (`python -m qftjax`)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            names.append(".".join(parts))
    return names


def _top_level_imports(path: pathlib.Path):
    """(lineno, top-level name, at module level?) of every absolute import in the file."""
    tree = ast.parse(path.read_text(), str(path))
    module_level = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name.split(".")[0], id(node) in module_level
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module.split(".")[0], id(node) in module_level


def test_every_module_imports_in_this_environment():
    names = _module_names()
    assert len(names) > 100, names          # the walk found the packages
    code = "import importlib, sys\nfor n in sys.argv[1:]:\n    importlib.import_module(n)\nprint('ok', len(sys.argv) - 1)"
    r = subprocess.run([sys.executable, "-c", code, *names], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.split() == ["ok", str(len(names))]


def test_every_third_party_import_is_declared():
    core, extras = _declared()
    in_extras = set().union(*extras.values())
    std = set(sys.stdlib_module_names) | set(PACKAGES) | {"__future__"}
    undeclared, eager_optional = [], []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for lineno, top, module_level in _top_level_imports(path):
                if top in std:
                    continue
                dist = _norm(DIST.get(top, top))
                where = f"{path.relative_to(ROOT)}:{lineno} {top}"
                if dist in core:
                    continue
                if dist not in in_extras:
                    undeclared.append(where)
                elif module_level:
                    eager_optional.append(where)   # an extra's package must be imported lazily
    assert not undeclared, "imported but declared nowhere in pyproject.toml:\n" + "\n".join(undeclared)
    assert not eager_optional, "optional packages imported at module level:\n" + "\n".join(eager_optional)


def test_the_store_package_is_a_runtime_dependency():
    core, _ = _declared()
    assert "pyarrow" in core                # the main job's certificate stores Parquet chunks


def test_missing_optional_package_names_feature_package_and_command():
    with pytest.raises(MissingPackageError) as e:
        import_optional("qftjax_no_such_package", "the widget export")
    text = str(e.value)
    assert text.startswith("the widget export needs the Python package 'qftjax_no_such_package'")
    assert "python -m pip install qftjax_no_such_package" in text
    with pytest.raises(MissingPackageError, match=r"the ray executor .*pip install -e \"\.\[distributed\]\""):
        raise MissingPackageError("the ray executor", "ray", install_command("ray"))
    with pytest.raises(MissingPackageError, match="cma_is_absent"):
        require_installed("cma_is_absent", "a CMA-ES baseline")


def test_a_broken_dependency_of_an_installed_package_is_not_reported_as_missing(tmp_path):
    (tmp_path / "qftjax_half_installed.py").write_text("import qftjax_its_missing_dependency\n")
    sys.path.insert(0, str(tmp_path))
    try:
        with pytest.raises(ModuleNotFoundError, match="qftjax_its_missing_dependency"):
            import_optional("qftjax_half_installed", "a feature")
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("qftjax_half_installed", None)


def test_cli_refuses_ray_executor_without_ray_naming_the_install(tmp_path):
    """With ray hidden from the interpreter, `qftjax certify --executor ray` exits 2 at once with
    the sentence, and writes nothing."""
    hide = tmp_path / "hide"
    hide.mkdir()
    (hide / "sitecustomize.py").write_text(
        "import importlib.abc, sys\n"
        "class _Hide(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'ray' or name.startswith('ray.'):\n"
        "            raise ModuleNotFoundError(\"No module named 'ray'\", name='ray')\n"
        "        return None\n"
        "sys.meta_path.insert(0, _Hide())\n")
    env = {"PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(hide)}
    out = tmp_path / "cert"
    r = subprocess.run([sys.executable, "-m", "qftjax", "certify", "--config", "paper", "--out", str(out),
                        "--executor", "ray", "--n", "4"], capture_output=True, text=True, cwd=ROOT, env=env)
    assert r.returncode == 2, r.stderr[-2000:]
    last = r.stderr.strip().splitlines()[-1]
    assert "needs the Python package 'ray'" in last and '.[distributed]' in last, last
    assert not out.exists()


def test_ci_runs_the_readme_test_command_in_a_new_environment():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    cmds = re.findall(r"```bash\n(python -m pip install -e \"\.\[test[^\n]*pytest)\n```", readme)
    assert len(cmds) == 1, cmds                      # the README's one test command ...
    assert cmds[0] in ci.splitlines()                # ... is a line of .ci/run, verbatim
    lines = [ln.strip() for ln in ci.splitlines()]
    assert any(ln.startswith("python3 -m venv ") for ln in lines)     # made by CI itself
    assert lines.index(next(ln for ln in lines if ln.startswith("source "))) < lines.index(cmds[0])
    assert "python -m pytest -m slow" in lines       # and the slow tests run too
