"""Hooks for the project's own tests; each does nothing unless its environment variable is set.

``QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT=S`` (or ``S:KIND``): the first checkpoint a process writes
(of that kind: ``tuner``, the QFT tuner's round state; ``chunk``, a certificate's sample chunk;
``sweep``, a sweep's finished variant; ``joint``, the joint tuning's step state) is followed by a
pause of up to S seconds (at most 60), so an interruption test can signal the command at a
known point, when it cannot have finished yet.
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
