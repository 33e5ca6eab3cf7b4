"""The ``qftjax`` command: one door to every study.

Sub-commands live in :mod:`experiments.commands`, one module each, discovered at start-up. A
module defines ``NAME`` (the sub-command), ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``. Bad input (:class:`qftjax.errors.QFTInputError`) exits with code 2.
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from qftjax.errors import QFTInputError

import experiments.commands as _commands


def _command_modules():
    mods = []
    for info in sorted(pkgutil.iter_modules(_commands.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"experiments.commands.{info.name}")
        if hasattr(mod, "NAME") and hasattr(mod, "run"):
            mods.append(mod)
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="qftjax", description="QFT robust control design, simulation and certification (JAX)."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for mod in _command_modules():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def _configure_runtime() -> None:
    """The command's global choices (the library makes none): 64-bit JAX, headless plots."""
    import matplotlib

    matplotlib.use("Agg")
    import qftjax

    qftjax.enable_x64()


def main(argv: list[str] | None = None) -> int:
    _configure_runtime()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except QFTInputError as exc:
        print(f"qftjax {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"qftjax {args.command}: interrupted; completed work is kept and a re-run resumes",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
