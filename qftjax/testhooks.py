"""Hooks for the project's own tests; each does nothing unless its environment variable is set.

``QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT=S``: the first checkpoint a process writes (the tuner's
round state, a certificate's sample chunk, a sweep's finished variant) is followed by a pause
of up to S seconds (at most 60), so an interruption test can signal the command at a known
point, when it cannot have finished yet.
"""
from __future__ import annotations

import os
import time

PAUSE_AFTER_CHECKPOINT = "QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT"
MAX_PAUSE_S = 60.0
_paused = False


def pause_after_checkpoint() -> None:
    """Test hook: after the process's first checkpoint, sleep up to $QFTJAX_TEST_PAUSE_AFTER_CHECKPOINT s."""
    global _paused
    value = os.environ.get(PAUSE_AFTER_CHECKPOINT)
    if not value or _paused:
        return
    _paused = True
    try:
        seconds = min(max(float(value), 0.0), MAX_PAUSE_S)
    except ValueError:
        return
    end = time.monotonic() + seconds
    while time.monotonic() < end:         # small steps: a signal handler that raises ends it at once
        time.sleep(0.05)
