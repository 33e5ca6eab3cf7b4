"""Helpers for tests that drive ``qftjax`` subprocesses."""
from __future__ import annotations

import time


def wait_for(cond, timeout_s: float, poll_s: float = 0.1) -> bool:
    """Poll ``cond()`` until it is true (True) or ``timeout_s`` passes (False)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if cond():
            return True
        time.sleep(poll_s)
    return False
