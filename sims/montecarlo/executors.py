"""Executors of chunk tasks: ``local`` (this process, in order) and ``ray`` (one Ray task per chunk).

A task is ``fn(start, stop) -> dict of arrays``; results come back in completion order as
``(start, stop, columns)`` so the caller can stream them to the store. The function must be
picklable for Ray (a module-level callable or a frozen dataclass with ``__call__``).

Faults with Ray: a task whose worker process dies is run again on another worker (up to
:data:`MAX_RETRIES` times; an exception the chunk itself raises is its result and is not
retried), and only the driver (the caller) writes what comes back, once per chunk. A cluster
that cannot be reached (nothing answers at ``address``, ``ray.init`` fails), that stops
answering during the run (its GCS unreachable for :data:`LOST_AFTER_S`) or that loses a chunk
for good raises :class:`RayClusterLost`, a :class:`~qftjax.errors.QFTInputError` (the CLI's
one-line error, exit 2); every chunk returned before was handed to the caller, so a re-run into
the same store resumes from them, on either executor.
"""
from __future__ import annotations

import socket
import time
from typing import Any, Callable, Iterator

from qftjax.errors import QFTInputError

EXECUTORS = ("local", "ray")
MAX_RETRIES = 3         # runs again of a chunk whose worker died (Ray's system failures only)
PROBE_S = 1.0           # the driver checks the cluster after each wait this long without a result
LOST_AFTER_S = 10.0     # the GCS unreachable this long: the cluster is lost (Ray ends a driver after 60 s)


class RayClusterLost(QFTInputError):
    """The Ray cluster could not be reached or stopped working; the finished chunks are kept."""

    def __init__(self, address: str | None, reason: str):
        super().__init__("--address" if address else "--executor ray", address or "a local Ray",
                         f"a running Ray cluster ({reason}); the finished chunks are kept: a re-run into the "
                         "same --out continues from them (with --resume where the command has it; "
                         "--executor local works)")


def run_local(fn: Callable, ranges) -> Iterator[tuple[int, int, dict]]:
    for a, b in ranges:
        yield a, b, fn(a, b)


def run_ray(fn: Callable, ranges, address: str | None = None, num_cpus: int | None = None,
            max_in_flight: int | None = None, setup: Callable | None = None
            ) -> Iterator[tuple[int, int, dict]]:
    """Each chunk a Ray task (``ray.init(address)``; local cluster when ``address`` is None).
    ``setup()`` runs in the worker before each task (e.g. ``qftjax.enable_x64``: a worker is a
    fresh process with none of the caller's runtime choices). Faults: see the module docstring."""
    from qftjax.optional import import_optional
    ray = import_optional("ray", "the ray executor")
    _connect(ray, address, num_cpus)
    gcs = ray.get_runtime_context().gcs_address
    remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)(_call)
    fn_ref = ray.put(fn)
    ranges = list(ranges)
    cap = max_in_flight or max(1, int(ray.cluster_resources().get("CPU", 1)))
    pending: list[Any] = []          # ray.ObjectRef of each chunk in flight
    meta: dict[Any, tuple[int, int]] = {}
    i, down_since = 0, None
    while i < len(ranges) or pending:
        while i < len(ranges) and len(pending) < cap:
            a, b = ranges[i]
            ref = remote.remote(fn_ref, a, b, setup)
            pending.append(ref)
            meta[ref] = (a, b)
            i += 1
        done, pending = ray.wait(pending, num_returns=1, timeout=PROBE_S)
        if not done:     # Ray retries a dead GCS for a minute, then ends this process: check it here
            if _reachable(gcs, PROBE_S):
                down_since = None
            elif down_since is None:
                down_since = time.monotonic()
            elif time.monotonic() - down_since >= LOST_AFTER_S:
                lost = ", ".join(f"[{a}, {b})" for a, b in sorted(meta.values()))
                raise RayClusterLost(address, f"it stopped answering during the run, {lost} unfinished")
            continue
        down_since = None
        for ref in done:
            a, b = meta.pop(ref)
            try:
                cols = ray.get(ref)
            except ray.exceptions.RayTaskError:     # the chunk's own exception (its type kept)
                raise
            except ray.exceptions.RayError as exc:  # worker died past the retries, node or object lost
                raise RayClusterLost(address, f"chunk [{a}, {b}) was lost: {type(exc).__name__}: "
                                              f"{_first_line(exc)}") from None
            yield a, b, cols


def _connect(ray, address: str | None, num_cpus: int | None) -> None:
    if ray.is_initialized():
        return
    if address and not _reachable(address, 5.0):    # ray.init would retry it for minutes
        raise RayClusterLost(address, "nothing answers at that address")
    kw = dict(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False)
    try:
        if address:
            ray.init(address=address, **kw)
        else:
            ray.init(num_cpus=num_cpus, **kw)
    except (OSError, RuntimeError) as exc:      # ConnectionError, a version mismatch, a failed start
        raise RayClusterLost(address, f"ray.init failed: {type(exc).__name__}: {_first_line(exc)}") from None


def _reachable(address: str, timeout_s: float) -> bool:
    """A TCP connection to ``host:port`` opens (True also when ``address`` names no port, e.g.
    ``auto``: then Ray decides)."""
    host, _, port = address.split("://")[-1].rpartition(":")
    if not host or not port.isdigit():
        return True
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError:
        return False
    return True


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[0][:300] if lines else ""


def _call(fn, a, b, setup=None):
    from qftjax.testhooks import hold_task
    if setup is not None:
        setup()
    hold_task(type(fn).__name__, a, b)
    return fn(a, b)


def run_tasks(fn: Callable, ranges, executor: str = "local", address: str | None = None,
              num_cpus: int | None = None, setup: Callable | None = None):
    if executor not in EXECUTORS:
        raise QFTInputError("executor", executor, f"one of {list(EXECUTORS)}")
    if executor == "ray":
        return run_ray(fn, ranges, address, num_cpus, setup=setup)
    return run_local(fn, ranges)
