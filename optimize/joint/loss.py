"""Time-domain losses of a batch of flights, their aggregation across the batch, and the exact
(numpy) evaluation metrics reported on validation and test flights.

Per sample (series recorded every position tick):

* ``position_aad``: mean Euclidean distance |est − ref| of the navigation estimate from the
  reference (m; what the position loop controls and a flight log records), or with
  ``position_measure = "true"`` (and without a navigation model) |pos − ref|, the scenarios'
  ``pos_aad_norm_m``;
* ``attitude_aad``: mean |roll, pitch − setpoint| over both axes (deg), ``att_aad_deg``;
* disturbance cases: ``peak`` = max |attitude error| on the disturbed axis after the onset
  (deg) and ``recovery`` = its mean from 1 s after the onset on (deg): small when the
  disturbance is attenuated within about 1 s (a smooth surrogate of the attenuation time);
* penalties: rotor saturation (mean softplus excess of rotor speed over 95 % ω_max, smooth),
  tilt (mean softplus excess of |roll|, |pitch| over the limit, deg), effort (mean squared
  roll/pitch setpoint, deg²), failure (fraction of the flight lost to a divergence; no gradient).

Aggregation across the batch: ``mean``, ``worst_k`` (mean of the k largest) or ``cvar``
(CVaR_α: mean of the largest ⌈(1 − α)·B⌉).
"""
from __future__ import annotations

import math
from typing import cast

import jax
import jax.numpy as jnp
import numpy as np

from sims.rollout import STATUS_OK

DEG = 180.0 / math.pi


def _soft_excess(x, limit, width):
    return width * jax.nn.softplus((x - limit) / width)


def sample_terms(res, cfg, onset_s, is_disturbance, disturbed_axis: int, omega_max,
                 tilt_limit_deg: float, position_measure: str = "estimate") -> dict:
    """Per-sample loss terms (B,) of a RolloutResult with series. ``onset_s`` and
    ``is_disturbance`` (1.0/0.0) are arrays, so cases of one SimConfig share a trace."""
    ser = res.series
    t = ser["t"]
    att_err = (ser["euler"][..., :2] - ser["sp"][..., :2]) * DEG            # (B, T, 2)
    pos = ser["est_pos"] if position_measure == "estimate" and "est_pos" in ser else ser["pos"]
    pos_err = jnp.sqrt(jnp.sum((pos - ser["ref_pos"]) ** 2, -1) + 1e-12)
    n_ticks = cfg.n_pos * cfg.ratio
    out = {"position_aad": jnp.mean(pos_err, -1) if cfg.mode == "free" else jnp.zeros(pos_err.shape[:1]),
           "attitude_aad": jnp.mean(jnp.abs(att_err), (-1, -2)),
           "failure": jax.lax.stop_gradient(1.0 - res.metrics["ticks"] / n_ticks)}
    ax = jnp.abs(att_err[..., disturbed_axis])
    tt = t if t.ndim == 1 else t[0]
    after = tt >= onset_s
    late = tt >= onset_s + 1.0
    out["peak"] = is_disturbance * jnp.max(jnp.where(after[None], ax, 0.0), -1)
    out["recovery"] = is_disturbance * jnp.sum(jnp.where(late[None], ax, 0.0), -1) / jnp.maximum(jnp.sum(late), 1)
    rot = ser["rotor"] / omega_max[:, None, None]
    out["saturation"] = jnp.mean(_soft_excess(rot, 0.95, 0.01), (-1, -2))
    tilt = jnp.abs(ser["euler"][..., :2]) * DEG
    out["tilt"] = jnp.mean(_soft_excess(tilt, tilt_limit_deg, 1.0), (-1, -2))
    out["effort"] = jnp.mean((ser["sp"][..., :2] * DEG) ** 2, (-1, -2))
    return out


def sample_loss(terms: dict, weights) -> jnp.ndarray:
    return cast(jnp.ndarray, sum(getattr(weights, k) * v for k, v in terms.items()))  # terms: never empty


def aggregate(losses, how: str, alpha: float = 0.5, k: int = 4):
    """Batch aggregate of per-sample losses (B,): mean, mean of the k worst, or CVaR_α."""
    B = losses.shape[0]
    if how == "mean":
        return jnp.mean(losses)
    srt = jnp.sort(losses)[::-1]
    if how == "worst_k":
        return jnp.mean(srt[:min(k, B)])
    n = max(1, int(math.ceil((1.0 - alpha) * B)))
    return jnp.mean(srt[:n])


# ----------------------------------------------------------------------------- exact metrics
def flight_metrics(res, geo) -> dict:
    """Exact per-case metrics (numpy, means over samples with status ok), as the scenarios
    report them: position_aad_m, attitude_aad_deg, with navigation position_aad_est_m (|estimate −
    reference|, what a flight log measures) and navigation_error_m (|estimate − truth|: the floor
    of position_aad_m for a stack that tracks its estimate perfectly), and for disturbance cases
    hanging_mass_peak_deg and attenuation_time_s (first time after the peak the disturbed-axis
    error is below max(10 % of the peak, 1°))."""
    r = jax.tree_util.tree_map(np.asarray, res)
    ser = r.series
    ok = r.status == STATUS_OK
    t = ser["t"][0] if ser["t"].ndim == 2 else ser["t"]
    att_err = (ser["euler"][..., :2] - ser["sp"][..., :2]) * DEG
    pos = np.linalg.norm(ser["pos"] - ser["ref_pos"], axis=-1)
    mean = lambda v: float(np.mean(v[ok])) if ok.any() else None  # noqa: E731
    out = {"n_samples": int(ok.size), "n_ok": int(ok.sum()),
           "attitude_aad_deg": mean(np.mean(np.abs(att_err), (1, 2)))}
    if geo.cfg.mode == "free":
        out["position_aad_m"] = mean(pos.mean(1))
        if "est_pos" in ser:     # what a flight log shows: the estimate's distance from the reference,
            est = np.linalg.norm(ser["est_pos"] - ser["ref_pos"], axis=-1)     # and the estimate's error
            out["position_aad_est_m"] = mean(est.mean(1))
            out["navigation_error_m"] = mean(np.linalg.norm(ser["est_pos"] - ser["pos"], axis=-1).mean(1))
    if geo.onset_s is not None and geo.name.startswith("disturbance"):
        mag = np.abs(att_err[..., geo.disturbed_axis])
        sel = t >= geo.onset_s
        peak = mag[:, sel].max(1)
        rec_s: list[float] = []
        for b in range(mag.shape[0]):
            e = mag[b, sel]
            k = int(np.argmax(e))
            band = max(0.1 * e[k], 1.0)
            idx = np.flatnonzero(e[k:] <= band)
            rec_s.append(float(t[sel][k + idx[0]] - geo.onset_s) if idx.size else math.inf)
        rec = np.asarray(rec_s)
        out["hanging_mass_peak_deg"] = mean(peak)
        out["hanging_mass_peak_max_deg"] = float(peak[ok].max()) if ok.any() else None
        out["attenuation_time_s"] = mean(rec)
    return out
