"""The flown (sampled) loop, described once: the verifier, the tuner, the flown controller and the
simulator all read this one object, so the verified loop and the flown loop cannot drift apart."""
from __future__ import annotations

import math
from dataclasses import dataclass

from qftjax.errors import finite_number, require

FILTER_MODES = ("derivative", "error")


@dataclass(frozen=True)
class SampledLoop:
    """``[loop]``: the digital attitude loop as flown.

    rate_hz: controller sample rate (Hz). derivative_filter_hz: first-order low-pass (Hz) through
    which the derivative part is realised (``None`` = no filter). filter_mode: ``"derivative"``
    (only the polynomial/derivative part goes through the low-pass) or ``"error"`` (the whole
    error is filtered: C = IC·F). computation_delay_samples: whole samples between measurement
    and actuation. prewarp_rad_s: Tustin prewarp frequency (rad/s; ``None`` = plain Tustin).
    """

    rate_hz: float = 400.0
    derivative_filter_hz: float | None = 20.0
    filter_mode: str = "derivative"
    computation_delay_samples: int = 1
    prewarp_rad_s: float | None = None

    def __post_init__(self):
        def finite_pos(v):
            return finite_number(v) and v > 0
        require(finite_pos(self.rate_hz), "loop.rate_hz", self.rate_hz, "a sample rate > 0 Hz")
        nyq_hz = self.rate_hz / 2
        if self.derivative_filter_hz is not None:
            require(finite_pos(self.derivative_filter_hz) and self.derivative_filter_hz < nyq_hz,
                    "loop.derivative_filter_hz", self.derivative_filter_hz,
                    f"a cutoff > 0 Hz below the Nyquist frequency {nyq_hz:g} Hz (or omit it)")
        require(self.filter_mode in FILTER_MODES, "loop.filter_mode", self.filter_mode,
                f"one of {list(FILTER_MODES)}")
        d = self.computation_delay_samples
        require(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= 10,
                "loop.computation_delay_samples", d, "an integer 0..10")
        if self.prewarp_rad_s is not None:
            require(finite_pos(self.prewarp_rad_s) and self.prewarp_rad_s < math.pi * self.rate_hz,
                    "loop.prewarp_rad_s", self.prewarp_rad_s,
                    f"a frequency > 0 rad/s below Nyquist ({math.pi * self.rate_hz:g} rad/s), or omit it")

    @property
    def dt(self) -> float:
        """Sample period (s)."""
        return 1.0 / self.rate_hz

    @property
    def nyquist_rad_s(self) -> float:
        return math.pi * self.rate_hz

    @property
    def filter_cutoff_rad_s(self) -> float | None:
        """ω_f = 2π·derivative_filter_hz (rad/s), None without a filter."""
        return None if self.derivative_filter_hz is None else 2 * math.pi * self.derivative_filter_hz

    def warp(self, w, xp=None):
        """c·tan(ωT/2): the continuous frequency at which a Tustin image of this loop evaluated at
        e^{jωT} equals the continuous system (rad/s; NumPy or JAX like ``w``)."""
        from qftjax.linear.kernels import tustin_warp
        return tustin_warp(w, self.dt, self.prewarp_rad_s, xp)

    def to_json(self) -> dict:
        return dict(rate_hz=self.rate_hz, derivative_filter_hz=self.derivative_filter_hz,
                    filter_mode=self.filter_mode,
                    computation_delay_samples=self.computation_delay_samples,
                    prewarp_rad_s=self.prewarp_rad_s)
