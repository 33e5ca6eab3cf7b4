"""Lazy public exports for package ``__init__`` modules: importing a package stays cheap and
side-effect free; a name is imported from its module on first use."""
from __future__ import annotations

import importlib


def lazy_exports(package: str, targets: dict, public):
    """(``__getattr__``, ``__dir__``) for a package whose names ``targets`` maps to modules."""
    def __getattr__(name):
        if name in targets:
            return getattr(importlib.import_module(targets[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        return sorted(set(public) | set(targets))
    return __getattr__, __dir__
