"""Test-session set-up: the library changes no global state on import, so the tests switch JAX to
64-bit mode (frequency-domain references are float64) and matplotlib to the headless backend."""
import matplotlib

matplotlib.use("Agg")

import qftjax  # noqa: E402


qftjax.enable_x64()
