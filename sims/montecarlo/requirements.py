"""Per-sample requirement checks of the certificate: time-domain metrics from the nonlinear
simulator (attitude steps against the TU/TL envelope, the hanging mass, the square mission) and
the frequency-domain verdicts of each sampled vehicle's attitude axis.

Every function returns arrays over the samples of a chunk; a requirement's pass flag is
``<name>_ok``. A sample whose simulation diverged fails the requirement of that case (status ≠ ok
is a failure, never dropped).
"""
from __future__ import annotations

import math

import numpy as np

from sims.rollout import STATUS_OK

REQUIREMENTS = {
    "frequency": ("freq_continuous_ok", "freq_sampled_ok"),
    "step": ("step_envelope_ok", "step_status_ok"),
    "hanging_mass": ("hanging_peak_ok", "hanging_recovery_ok", "hanging_status_ok"),
    "square": ("square_pos_ok", "square_att_ok", "square_sat_ok", "square_status_ok"),
}


def step_envelope_violation(series, events, step_s: float, axis: str, env) -> np.ndarray:
    """Max distance (normalised step units) of the normalised response outside [TL, TU] over
    every step of the case, per sample."""
    from scipy import signal
    t = np.asarray(series["t"], float)
    t = t[0] if t.ndim == 2 else t
    ax = 0 if axis == "roll" else 1
    ang = np.asarray(series["euler"])[..., ax]
    worst = np.zeros(ang.shape[0])
    for e in events["steps"]:
        amp = math.radians(e["amp_deg"])
        win = (t > e["t"]) & (t <= e["t"] + step_s)
        tau = t[win] - e["t"]
        grid = np.linspace(0.0, tau[-1], 4 * tau.size + 1)
        hi = np.interp(tau, grid, signal.step(env[0], T=grid)[1])
        lo = np.interp(tau, grid, signal.step(env[1], T=grid)[1])
        y = ang[:, win] / amp
        worst = np.maximum(worst, np.maximum(np.maximum(y - hi, lo - y), 0.0).max(axis=1))
    return worst


def hanging_mass_metrics(series, onset_s: float, rotor: int, fraction: float):
    """(peak_deg, recovery_s) per sample: the disturbed axis' peak |attitude error| after the
    string goes taut, and the time from then until it is first back within ``fraction`` of the
    peak after the peak (inf if never within the run)."""
    t = np.asarray(series["t"], float)
    t = t[0] if t.ndim == 2 else t
    ax = 1 if rotor in (1, 3) else 0
    err = np.abs(np.asarray(series["euler"])[..., ax] - np.asarray(series["sp"])[..., ax])
    sel = t >= onset_s
    tt, ee = t[sel], err[:, sel]
    k = np.argmax(ee, axis=1)
    peak = ee[np.arange(ee.shape[0]), k]
    rec = np.full(ee.shape[0], math.inf)
    for b in range(ee.shape[0]):
        idx = np.flatnonzero(ee[b, k[b]:] <= fraction * peak[b])
        if idx.size:
            rec[b] = tt[k[b] + idx[0]] - onset_s
    return np.degrees(peak), rec


def status_ok(status) -> np.ndarray:
    return np.asarray(status) == STATUS_OK


def overall(columns: dict, classes) -> np.ndarray:
    """True where the sample meets every requirement of the checked classes."""
    ok = None
    for c in classes:
        for name in REQUIREMENTS[c]:
            if name in columns:
                v = np.asarray(columns[name], bool)
                ok = v if ok is None else ok & v
    assert ok is not None, "no column of the checked requirement classes"   # classes: non-empty
    return ok
