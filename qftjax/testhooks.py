"""Hooks for the project's own tests; each does nothing unless its environment variable is set.

``QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT=S`` (or ``S:KIND``): the first checkpoint a process writes
(of that kind: ``tuner``, the QFT tuner's round state; ``chunk``, a certificate's sample chunk;
``sweep``, a sweep's finished variant; ``joint``, the joint tuning's step state) is followed by a
pause of up to S seconds (at most 60), so an interruption test can signal the command at a
known point, when it cannot have finished yet.

``QFTJAX_TEST_PAUSE_HOLDING_OUT=S``: a command pauses up to S seconds (at most 60) right after it
has locked its ``--out`` directory, before any work (a second process on that directory, or a
kill, lands while the lock is held).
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
