"""The ``qftjax`` command: one door to every study.

Sub-commands live in :mod:`experiments.commands`, one module each, discovered at start-up. A
module defines ``NAME`` (the sub-command), ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``, and imports nothing heavy (JAX, the simulator) at module level: its
``run`` does. An optional ``light(args) -> bool`` marks invocations that compute nothing (no
64-bit JAX or plotting set-up). Bad input (:class:`qftjax.errors.QFTInputError`) exits with code 2 and
one line on stderr (the last: open progress bars are closed first) naming the file, the key,
the value and what is allowed. Ctrl-C (exit 130) and SIGTERM (exit 143) raise KeyboardInterrupt
in the command, which stops after its current chunk or stage, keeping what is complete.

A command with an ``--out`` holds that directory for its whole run (:mod:`experiments.out_lock`;
``LOCK_OUT = False`` in a command module opts out): a second process on it, or an unwritable
location, is refused at once (exit 2). A disk that fills up, or turns read-only, during the run
exits 4 with one line naming the path (:func:`experiments.output.storage_message`); atomic
outputs are discarded, so nothing incomplete looks finished.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import pkgutil
import signal
import sys

from qftjax.errors import NumericalError, QFTInputError

import experiments.commands as _commands

STORAGE_EXIT = 4        # the output could not be written (disk full, read-only, no permission)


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
        if getattr(mod, "COMPILE_CACHE", False):
            _add_compile_cache_arguments(p)
        p.set_defaults(_run=mod.run, _lock_out=getattr(mod, "LOCK_OUT", True),
                       _light=getattr(mod, "light", None))
    return parser


def _add_compile_cache_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="persistent JAX compilation cache directory (default: $QFTJAX_COMPILE_CACHE, else "
                        "~/.cache/qftjax/xla): the first run compiles, later runs with the same program "
                        "shapes load the compiled programs")
    g.add_argument("--no-compile-cache", action="store_true",
                   help="compile everything in this process, using no cache (also QFTJAX_COMPILE_CACHE=off)")


def _configure_compile_cache(args) -> None:
    """A compiling command uses the persistent compilation cache unless told not to
    (:mod:`optimize.compile_cache`); the stages it calls see the choice in ``args.compile_cache``
    and, when it is off, in ``$QFTJAX_COMPILE_CACHE`` (so no library call switches it on)."""
    import os

    from optimize.compile_cache import ENV, cli_choice, enable
    if args.compile_cache:               # asked for by name: it must be usable
        try:
            os.makedirs(args.compile_cache, exist_ok=True)
        except OSError as exc:
            raise QFTInputError("--compile-cache", args.compile_cache,
                                f"a directory this process can create and write ({exc.strerror or exc})") from None
    chosen = cli_choice(args.compile_cache, args.no_compile_cache)
    used = enable(chosen) if chosen else None
    args.compile_cache = used
    if used is None:
        os.environ[ENV] = "off"


def _configure_runtime() -> None:
    """The command's global choices (the library makes none): 64-bit JAX, headless plots. Made
    after parsing and before the command runs (command modules import no JAX at module level, so
    ``--help`` and the light commands start fast); skipped for a command whose ``light(args)``
    says it computes nothing (``config list``/``show``)."""
    import matplotlib

    matplotlib.use("Agg")
    import qftjax

    qftjax.enable_x64()


class _Stop:
    """The signal that stopped the command (SIGINT or SIGTERM), for the exit status."""
    signum = signal.SIGINT


@contextlib.contextmanager
def interrupt_signals():
    """SIGTERM raises KeyboardInterrupt (like Ctrl-C) while the command runs, so the same
    clean-exit path runs: atomic outputs are discarded, completed chunks and stages are kept."""
    def on_term(signum, frame):
        _Stop.signum = signum
        raise KeyboardInterrupt
    _Stop.signum = signal.SIGINT
    try:
        old = signal.signal(signal.SIGTERM, on_term)
    except ValueError:             # not the main thread (e.g. called from a test thread)
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _close_progress_bars() -> None:
    """Close open tqdm bars now, so none writes after the final message."""
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return
    for bar in list(getattr(tqdm, "_instances", ())):
        with contextlib.suppress(Exception):
            bar.close()


def _final(message: str) -> None:
    _close_progress_bars()
    sys.stdout.flush()
    sys.stderr.write(message + "\n")
    sys.stderr.flush()


def _output_held(args):
    """The lock of the command's ``--out`` (none for a command without one, or opted out)."""
    out = getattr(args, "out", None)
    if not (out and getattr(args, "_lock_out", False)):
        return contextlib.nullcontext()
    from experiments.out_lock import hold
    return hold(out)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    light = getattr(args, "_light", None)
    try:
        if not (light is not None and light(args)):
            _configure_runtime()
            if hasattr(args, "no_compile_cache"):
                _configure_compile_cache(args)
        with interrupt_signals(), _output_held(args):
            return int(args._run(args) or 0)
    except QFTInputError as exc:
        _final(f"qftjax {args.command}: error: {exc.one_line()}")
        return 2
    except NumericalError as exc:
        _final(f"qftjax {args.command}: numerical failure: {' '.join(str(exc).split())}")
        return 3
    except KeyboardInterrupt:
        name = "SIGTERM" if _Stop.signum == signal.SIGTERM else "interrupt"
        _final(f"qftjax {args.command}: stopped ({name}); completed work is kept and a re-run "
               "(with --resume where the command has it) continues")
        return 128 + int(_Stop.signum)
    except OSError as exc:
        from experiments.output import is_storage_error, storage_message
        if not is_storage_error(exc):
            raise
        _final(f"qftjax {args.command}: error: {storage_message(exc, getattr(args, 'out', None))}")
        return STORAGE_EXIT


if __name__ == "__main__":
    sys.exit(main())
