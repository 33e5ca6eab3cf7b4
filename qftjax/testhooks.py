"""Hooks for the project's own tests; each does nothing unless its environment variable is set.

``QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT=S`` (or ``S:KIND``): the first checkpoint a process writes
(of that kind: ``tuner``, the QFT tuner's round state; ``chunk``, a certificate's sample chunk;
``sweep``, a sweep's finished variant; ``joint``, the joint tuning's step state) is followed by a
pause of up to S seconds (at most 60), so an interruption test can signal the command at a
known point, when it cannot have finished yet.

``QFTJAX_TEST_PAUSE_HOLDING_OUT=S``: a command pauses up to S seconds (at most 60) right after it
has locked its ``--out`` directory, before any work (a second process on that directory, or a
kill, lands while the lock is held).

``QFTJAX_TEST_HOLD_TASK=DIR`` (in a Ray cluster's environment): chunk tasks mark which process
ran them, and one armed task holds until released (:func:`hold_task`), so a fault test can kill
a worker, or the cluster, while that chunk runs.
"""
from __future__ import annotations

import os
import time

PAUSE_AFTER_CHECKPOINT = "QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT"
MAX_PAUSE_S = 60.0
_paused = False


def pause_after_checkpoint(kind: str) -> None:
    """Test hook: after the process's first checkpoint (of the kind the variable names, if it
    names one), sleep up to $QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT s."""
    global _paused
    value = os.environ.get(PAUSE_AFTER_CHECKPOINT)
    if not value or _paused:
        return
    seconds_text, _, want = value.partition(":")
    if want and want != kind:
        return
    _paused = True
    try:
        seconds = min(max(float(seconds_text), 0.0), MAX_PAUSE_S)
    except ValueError:
        return
    end = time.monotonic() + seconds
    while time.monotonic() < end:         # small steps: a signal handler that raises ends it at once
        time.sleep(0.05)


PAUSE_HOLDING_OUT = "QFTJAX_TEST_PAUSE_HOLDING_OUT"


def pause_holding_out() -> None:
    """Test hook: right after a command has locked its ``--out`` (:mod:`experiments.out_lock`),
    before any work, sleep up to $QFTJAX_TEST_PAUSE_HOLDING_OUT s (at most 60), so a test can
    start a second process on the same directory, or kill this one, while it holds the lock."""
    value = os.environ.get(PAUSE_HOLDING_OUT)
    if not value:
        return
    try:
        seconds = min(max(float(value), 0.0), MAX_PAUSE_S)
    except ValueError:
        return
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        time.sleep(0.05)


HOLD_TASK = "QFTJAX_TEST_HOLD_TASK"
MAX_HOLD_S = 300.0


def hold_task(kind: str, start: int, stop: int) -> None:
    """Test hook of a chunk's Ray task (:mod:`sims.montecarlo.executors`; ``kind``: the task's
    class name, e.g. ``CertifyTask``), with ``$QFTJAX_TEST_HOLD_TASK=DIR``: each task that starts
    leaves ``DIR/ran_<kind>_<start>_<stop>_<pid>`` (which process ran which chunk, retries
    included); the first of its kind to find ``DIR/arm.<kind>`` claims it (a rename: one task in
    all, whatever the process), writes ``<pid> <start> <stop>`` to ``DIR/held.<kind>``, then
    waits up to 300 s for ``DIR/release``, so a test can kill the process holding a chunk's task,
    or the cluster, while the run cannot have finished."""
    value = os.environ.get(HOLD_TASK)
    if not value:
        return
    from pathlib import Path
    d = Path(value)
    try:
        (d / f"ran_{kind}_{start}_{stop}_{os.getpid()}").touch()
        os.rename(d / f"arm.{kind}", d / f"claimed.{kind}")
    except OSError:               # not armed, or another task holds it
        return
    tmp = d / f".held.{kind}.{os.getpid()}"
    tmp.write_text(f"{os.getpid()} {start} {stop}\n")
    os.replace(tmp, d / f"held.{kind}")
    end = time.monotonic() + MAX_HOLD_S
    while time.monotonic() < end and not (d / "release").exists():
        time.sleep(0.05)


KILL_AT = "QFTJAX_TEST_KILL_AT"
KILL_TRACE = "QFTJAX_TEST_KILL_TRACE"
# the places of the write path where :func:`kill_point` is called
KILL_POINTS = {
    "write-tmp": "a file's temporary copy written and fsynced, not yet renamed (qftjax.integrity)",
    "sidecar-written": "a sidecar record's header stored, its payload not yet (qftjax.integrity)",
    "record-stored": "right after a checked record (checkpoint, chunk) is stored (qftjax.integrity)",
    "json-tmp": "a JSON output's temporary file written, not yet renamed (experiments.output)",
    "outdir-commit": "an output directory complete in its temporary directory, not yet renamed",
    "outdir-aside": "the old output directory moved aside, the new one not yet in its place",
    "stage-start": "a stage of `qftjax run` about to start (not reached for a stage kept)",
    "stage-done": "a stage of `qftjax run` stored, the run's summary not yet updated",
}
_kill_counts: dict | None = None


def kill_point(point: str, where=None) -> None:
    """Test hook of a place in the write path (:data:`KILL_POINTS`). With
    ``$QFTJAX_TEST_KILL_AT=<point>:<n>`` the process sends itself SIGKILL at the n-th occurrence
    of ``point`` (no handler runs, nothing is flushed or cleaned up: a hard kill). With
    ``$QFTJAX_TEST_KILL_TRACE=FILE`` each occurrence is appended to FILE (``<point>\\t<where>\\t
    <pid>``, the occurrence that kills ends in ``\\tkill``), and occurrences are counted over every
    process that traced into FILE: a chain of kill-and-resume runs sharing FILE is killed at the
    first occurrence of ``point`` once the chain has reached it n times."""
    spec, trace = os.environ.get(KILL_AT), os.environ.get(KILL_TRACE)
    if spec or trace:
        _kill_point(point, where, spec, trace)


def _kill_point(point: str, where, spec: str | None, trace: str | None) -> None:
    global _kill_counts
    if _kill_counts is None:
        _kill_counts = {}
        if trace:
            try:
                with open(trace) as fh:
                    for line in fh:
                        name = line.split("\t", 1)[0]
                        _kill_counts[name] = _kill_counts.get(name, 0) + 1
            except FileNotFoundError:
                pass
    _kill_counts[point] = count = _kill_counts.get(point, 0) + 1
    want, _, n = (spec or "").rpartition(":")
    kill = bool(spec) and want == point and n.isdigit() and count >= int(n)
    if trace:
        end = "\tkill\n" if kill else "\n"
        with open(trace, "a") as fh:
            fh.write(f"{point}\t{where}\t{os.getpid()}{end}")
    if kill:
        import signal
        os.kill(os.getpid(), signal.SIGKILL)
        time.sleep(60)                # not reached: SIGKILL is delivered at once
