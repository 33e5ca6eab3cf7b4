"""Executors of chunk tasks: ``local`` (this process, in order) and ``ray`` (one Ray task per chunk).

A task is ``fn(start, stop) -> dict of arrays``; results come back in completion order as
``(start, stop, columns)`` so the caller can stream them to the store. The function must be
picklable for Ray (a module-level callable or a frozen dataclass with ``__call__``).
"""
from __future__ import annotations

from typing import Callable, Iterator

from qftjax.errors import QFTInputError

EXECUTORS = ("local", "ray")


def run_local(fn: Callable, ranges) -> Iterator[tuple[int, int, dict]]:
    for a, b in ranges:
        yield a, b, fn(a, b)


def run_ray(fn: Callable, ranges, address: str | None = None, num_cpus: int | None = None,
            max_in_flight: int | None = None, setup: Callable | None = None
            ) -> Iterator[tuple[int, int, dict]]:
    """Each chunk a Ray task (``ray.init(address)``; local cluster when ``address`` is None).
    ``setup()`` runs in the worker before each task (e.g. ``qftjax.enable_x64``: a worker is a
    fresh process with none of the caller's runtime choices)."""
    from qftjax.optional import import_optional
    ray = import_optional("ray", "the ray executor")
    if not ray.is_initialized():
        kw = dict(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False)
        if address:
            ray.init(address=address, **kw)
        else:
            ray.init(num_cpus=num_cpus, **kw)
    remote = ray.remote(num_cpus=1)(_call)
    fn_ref = ray.put(fn)
    ranges = list(ranges)
    cap = max_in_flight or max(1, int(ray.cluster_resources().get("CPU", 1)))
    pending, meta, i = [], {}, 0
    while i < len(ranges) or pending:
        while i < len(ranges) and len(pending) < cap:
            a, b = ranges[i]
            ref = remote.remote(fn_ref, a, b, setup)
            pending.append(ref)
            meta[ref] = (a, b)
            i += 1
        done, pending = ray.wait(pending, num_returns=1)
        for ref in done:
            a, b = meta.pop(ref)
            yield a, b, ray.get(ref)


def _call(fn, a, b, setup=None):
    if setup is not None:
        setup()
    return fn(a, b)


def run_tasks(fn: Callable, ranges, executor: str = "local", address: str | None = None,
              num_cpus: int | None = None, setup: Callable | None = None):
    if executor not in EXECUTORS:
        raise QFTInputError("executor", executor, f"one of {list(EXECUTORS)}")
    if executor == "ray":
        return run_ray(fn, ranges, address, num_cpus, setup=setup)
    return run_local(fn, ranges)
