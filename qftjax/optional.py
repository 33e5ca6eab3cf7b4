"""Optional packages: imported where a feature needs them, with one sentence naming the feature,
the package and the install command when one is missing."""
from __future__ import annotations

import importlib
from types import ModuleType

from qftjax.errors import QFTInputError

# extra of this project's pyproject.toml that brings each optional package
EXTRA_OF = {"ray": "distributed", "cma": "bench", "control": "test", "skfuzzy": "test",
            "hypothesis": "test"}
# distribution name where it differs from the import name
DIST_OF = {"skfuzzy": "scikit-fuzzy", "control": "control"}


class MissingPackageError(QFTInputError):
    """A feature was asked for whose optional package is not installed (the CLI exits 2)."""

    def __init__(self, feature: str, package: str, install: str):
        super().__init__(feature, package, f"install it with: {install}")
        self.package = package
        self.install = install
        self.args = (f"{feature} needs the Python package {package!r}, which is not installed; "
                     f"install it with: {install}",)

    def __str__(self) -> str:
        return self.args[0]


def install_command(module: str) -> str:
    """The pip command that brings ``module`` (the project's extra where it has one)."""
    extra = EXTRA_OF.get(module)
    if extra:
        return f"python -m pip install -e \".[{extra}]\" (or: python -m pip install {DIST_OF.get(module, module)})"
    return f"python -m pip install {DIST_OF.get(module, module)}"


def import_optional(module: str, feature: str) -> ModuleType:
    """``importlib.import_module(module)``, or :class:`MissingPackageError` naming ``feature``
    (what the user asked for, e.g. "the certificate's ray executor")."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split(".")[0]
        if exc.name is not None and exc.name.split(".")[0] != top:
            raise                      # the package is there but one of its own imports failed
        raise MissingPackageError(feature, top, install_command(top)) from None


def require_installed(module: str, feature: str) -> None:
    """Refuse ``feature`` at once when ``module`` is not installed (found without importing it)."""
    import importlib.util
    try:
        spec = importlib.util.find_spec(module)
    except ImportError:            # a parent package is missing (or an import hook refuses it)
        spec = None
    if spec is None:
        raise MissingPackageError(feature, module, install_command(module))
