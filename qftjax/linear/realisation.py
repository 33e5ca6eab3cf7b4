"""How a continuous controller is flown: derivative filtering and the sampled loop."""
from __future__ import annotations

import numpy as np

from qftjax.errors import QFTInputError
from qftjax.linear.tf import TransferFunction


def split_polynomial_part(G: TransferFunction) -> tuple[np.ndarray, TransferFunction]:
    """G = q(s) + G_p(s) with q a polynomial (descending coefficients) and G_p strictly proper
    (or biproper constant absorbed in q)."""
    t = G.trimmed()
    num, den = np.asarray(t.num, float), np.asarray(t.den, float)
    if num.ndim > 1:
        raise QFTInputError("controller", "batched", "realise one controller at a time")
    q, r = np.polydiv(num, den)
    r = r if r.size else np.zeros(1)
    return q, TransferFunction(r, den)


def with_derivative_filter(G: TransferFunction, cutoff_hz: float | None) -> TransferFunction:
    """Realise the polynomial (derivative) part of ``G`` through a first-order low-pass at
    ``cutoff_hz``: each term c_k·s^k becomes c_k·s^k / (s/ω_f + 1)^k, as when the error is
    filtered before it is differentiated. Proper controllers and ``cutoff_hz=None`` pass through."""
    if cutoff_hz is None:
        return G
    if not (cutoff_hz > 0 and np.isfinite(cutoff_hz)):
        raise QFTInputError("discrete.derivative_filter_hz", cutoff_hz, "a cutoff > 0 Hz (or omit it)")
    q, Gp = split_polynomial_part(G)
    wf = 2 * np.pi * cutoff_hz
    out = Gp
    deg = q.size - 1
    for i, c in enumerate(q):
        k = deg - i
        if c == 0:
            continue
        if k == 0:
            out = out + float(c)
            continue
        num = np.zeros(k + 1)
        num[0] = c
        den = np.array([1.0])
        for _ in range(k):
            den = np.convolve(den, [1.0 / wf, 1.0])
        out = out + TransferFunction(num, den)
    return TransferFunction(out.num, out.den, G.delay, None)


def sampled_loop_parts(G: TransferFunction, P: TransferFunction, rate_hz: float,
                       derivative_filter_hz: float | None = None, prewarp_rad_s: float | None = None,
                       computation_delay_samples: int = 1):
    """Discrete controller (Tustin of the filtered G), ZOH plant (batched) and the loop
    L_d = G_d·P_d·z^-(delay), all at ``rate_hz``. The plant's own delay is rounded to samples."""
    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise QFTInputError("discrete.rate_hz", rate_hz, "a sample rate > 0 Hz")
    if computation_delay_samples < 0:
        raise QFTInputError("discrete.computation_delay_samples", computation_delay_samples, "an integer >= 0")
    dt = 1.0 / rate_hz
    Gf = with_derivative_filter(G, derivative_filter_hz)
    Gd = Gf.c2d(dt, "tustin", prewarp_rad_s)
    plant_delay = np.round(np.asarray(P.delay) / dt) * dt
    Pd = TransferFunction(P.num, P.den, 0.0).c2d(dt, "zoh")
    Pd = TransferFunction(Pd.num, Pd.den, plant_delay, dt)
    delay = TransferFunction(np.array([1.0]), np.array([1.0]), computation_delay_samples * dt, dt)
    return Gd, Pd, delay
