"""Test-session set-up: the library changes no global state on import, so the tests switch JAX to
64-bit mode (frequency-domain references are float64) and matplotlib to the headless backend."""
import matplotlib

matplotlib.use("Agg")

import qftjax  # noqa: E402
from hypothesis import settings  # noqa: E402

# property tests draw the same examples on every run (a red CI is reproducible, a green one is
# not luck), and keep no example database between runs
settings.register_profile("qftjax", derandomize=True, database=None)
settings.load_profile("qftjax")


qftjax.enable_x64()


def _share_compiled_programs() -> None:
    """One persistent JAX compilation cache for every ``qftjax`` subprocess the tests start
    (``QFTJAX_COMPILE_CACHE``, :mod:`optimize.compile_cache`): the CLI tests start many processes
    that compile the same programs. ``QFTJAX_TEST_COMPILE_CACHE`` names the directory (``.ci/run``
    shares one between its two pytest calls); otherwise a temporary one per session.

    Not enabled in this (pytest) process at start (in-process CLI calls still switch it on):
    once, the persistent cache was seen to serve a program compiled for one controller to another
    one defined in a test module (``tests/test_rollout.py``'s ``_NaNAttitude`` as ``PIDAttitude``).
    It did not reproduce since (13 sims test files twice with the in-process cache warm on the
    second run, and standalone scripts loading both programs in either order), so the cause is
    unknown; keeping in-process compiles in memory keeps the tests independent of it."""
    import atexit
    import os
    import shutil
    import tempfile

    from optimize.compile_cache import ENV
    path = os.environ.get("QFTJAX_TEST_COMPILE_CACHE")
    if not path:
        path = tempfile.mkdtemp(prefix="qftjax-test-cache-")
        atexit.register(shutil.rmtree, path, True)
    os.environ[ENV] = path


_share_compiled_programs()
