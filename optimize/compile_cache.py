"""The persistent JAX compilation cache, and a count of what a process compiles.

Compiling the tuner's solver, worst-case search and prefilter fit, and the simulator's rollouts,
is most of a cold run's time; with the cache, a later *process* on the same program shapes loads
the compiled executables instead (keyed by the program, the XLA flags and the versions, so a
cached executable is the one XLA would compile).

- The ``qftjax`` commands that compute use it by default, in the user's cache directory
  (:func:`default_dir`: ``$XDG_CACHE_HOME/qftjax/xla``, else ``~/.cache/qftjax/xla``; the
  platform's cache folder on macOS and Windows). JAX does not evict entries (its LRU bound needs
  the ``filelock`` package, which qftjax does not depend on): ``qftjax doctor`` reports the
  directory's size, and deleting it is safe. ``--compile-cache DIR`` or ``$QFTJAX_COMPILE_CACHE`` moves it;
  ``--no-compile-cache`` (or ``QFTJAX_COMPILE_CACHE=off``) switches it off. ``qftjax bench`` keeps
  it off: its compile times are cold ones.
- Library calls (``experiments.pipeline`` from Python, the tuners) use it only when asked
  (:func:`enable` with a directory, or ``$QFTJAX_COMPILE_CACHE``).

:class:`CompileLog` counts the XLA compilations of a process (and the executables the cache
served instead), so a run can report how many distinct programs it compiled.
"""
from __future__ import annotations

import os
import sys
import threading
import warnings

ENV = "QFTJAX_COMPILE_CACHE"
OFF_VALUES = ("off", "none", "no", "0", "false")


def default_dir() -> str:
    """The command's cache directory when none is named: ``$XDG_CACHE_HOME/qftjax/xla`` (else
    ``~/.cache/qftjax/xla``); ``~/Library/Caches/qftjax/xla`` on macOS, ``%LOCALAPPDATA%\\qftjax\\xla``
    on Windows."""
    home = os.path.expanduser("~")
    if sys.platform == "darwin":
        base = os.path.join(home, "Library", "Caches")
    elif sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or os.path.join(home, "AppData", "Local")
    else:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(home, ".cache")
    return os.path.join(base, "qftjax", "xla")


def _env_choice() -> tuple[bool, str | None]:
    """(set, directory or None when it says off) of ``$QFTJAX_COMPILE_CACHE``."""
    value = os.environ.get(ENV)
    if value is None:
        return False, None
    value = value.strip()
    return True, (None if not value or value.lower() in OFF_VALUES else value)


def cli_choice(path: str | None, disabled: bool) -> str | None:
    """The directory the ``qftjax`` command uses: None with ``--no-compile-cache``, else
    ``--compile-cache DIR``, else ``$QFTJAX_COMPILE_CACHE`` (None when it says off), else
    :func:`default_dir`."""
    if disabled:
        return None
    if path:
        return path
    given, value = _env_choice()
    return value if given else default_dir()


def enable(path: str | None = None) -> str | None:
    """Enable the cache at ``path`` (or ``$QFTJAX_COMPILE_CACHE`` unless it says off); returns the
    directory used, or None (not asked, or the directory cannot be made: a warning says so and
    the process compiles without the cache)."""
    if not path:
        path = _env_choice()[1]
    if not path:
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as exc:
        warnings.warn(f"compile cache {path!r} not usable ({exc.strerror or exc}); compiling without it "
                      f"(--compile-cache DIR or ${ENV} moves it, --no-compile-cache switches it off)",
                      stacklevel=2)
        return None
    import jax
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return str(path)


class CompileLog:
    """Counts of the process's XLA compilations from the moment of :meth:`start` (JAX's
    monitoring events): ``compiled`` (backend compilations, every jitted program and each small
    eager operation's), ``compiled_over_1s`` (the programs that cost compile time: rollouts,
    gradients, the tuner's kernels), their compile seconds, and ``cache_hits`` (executables loaded
    from the persistent cache instead of compiled)."""

    _lock = threading.Lock()
    _installed = False
    _totals = {"compiled": 0, "compiled_over_1s": 0, "compile_s": 0.0, "compile_over_1s_s": 0.0,
               "cache_hits": 0}

    def __init__(self) -> None:
        self._install()
        self._start = dict(self._totals)

    @classmethod
    def _install(cls) -> None:
        with cls._lock:
            if cls._installed:
                return
            from jax import monitoring
            pending = threading.local()   # a cache hit is reported inside the compile event it ends

            def on_event(event: str, **_kw: str | int) -> None:
                if event == "/jax/compilation_cache/cache_hits":
                    pending.hit = True

            def on_duration(event: str, duration_secs: float, **_kw: str | int) -> None:
                if event != "/jax/core/compile/backend_compile_duration":
                    return
                t = cls._totals
                if getattr(pending, "hit", False):
                    pending.hit = False
                    t["cache_hits"] += 1
                    return
                t["compiled"] += 1
                t["compile_s"] += duration_secs
                if duration_secs >= 1.0:
                    t["compiled_over_1s"] += 1
                    t["compile_over_1s_s"] += duration_secs

            monitoring.register_event_duration_secs_listener(on_duration)
            monitoring.register_event_listener(on_event)
            cls._installed = True

    def counts(self) -> dict:
        """The counts since this log was made (seconds rounded to 0.1 s)."""
        d = {k: v - self._start[k] for k, v in self._totals.items()}
        return {k: (round(v, 1) if isinstance(v, float) else v) for k, v in d.items()}
