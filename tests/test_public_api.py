"""Curated package APIs: every name in each ``__all__`` resolves (lazily), importing a package
imports none of its sub-modules (``qftjax/__init__`` itself needs only ``qftjax.errors``), and an
unknown name raises AttributeError."""
import importlib
import subprocess
import sys

import pytest

PACKAGES = ("sims", "sims.controllers", "sims.vehicle", "sims.environment", "optimize",
            "qftjax.linear")


@pytest.mark.parametrize("pkg", PACKAGES)
def test_every_exported_name_resolves(pkg):
    mod = importlib.import_module(pkg)
    assert mod.__all__ and len(set(mod.__all__)) == len(mod.__all__)
    missing = [n for n in mod.__all__ if getattr(mod, n, None) is None]
    assert not missing, missing
    assert set(mod.__all__) <= set(dir(mod))
    with pytest.raises(AttributeError):
        getattr(mod, "no_such_name")


def test_import_is_lazy():
    """A fresh interpreter importing every package loads no sub-module and leaves x64 off."""
    code = ("import sys, jax\n"
            f"pk = {PACKAGES!r}\n"
            "before = set(sys.modules)\n"
            "for p in pk: __import__(p)\n"
            "new = sorted(m for m in set(sys.modules) - before if m.split('.')[0] in "
            "('sims', 'optimize', 'qftjax') and m not in pk + ('qftjax', 'qftjax.errors', 'qftjax.lazy'))\n"
            "print(new, jax.config.jax_enable_x64)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[] False", out.stdout + out.stderr
