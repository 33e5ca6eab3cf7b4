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
