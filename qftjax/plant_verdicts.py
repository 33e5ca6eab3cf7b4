"""Per-plant verdicts of a QFT design: every spec, closed-loop stability and margins, for the
continuous loop and the flown sampled loop, as arrays over the plants (for Monte Carlo
certification, where each sampled plant passes or fails on its own).

Same checks and grids as :func:`qftjax.verify.verify` (which reports the worst plant); a margin
is in dB, positive = met.
"""
from __future__ import annotations

import numpy as np

from qftjax import require_x64
from qftjax.linear import closed_loop
from qftjax.linear.margins import as_np, margins, nyquist_unstable_count, stable_by_poles
from qftjax.linear.realisation import sampled_controller, sampled_loop_parts
from qftjax.loop import SampledLoop
from qftjax.verify import _rational_loop, _series, _weight_db, dense_grid, freqresp_np, plant_coeffs_np

TOL_DB = 1e-9


def spec_margins_db(specs, w, L, P, G, F) -> dict:
    """Worst margin (dB) of each spec over ``w`` for each plant: {name: (n_plants,)}."""
    out = {}
    for spec in specs:
        m = spec.applies(w)
        if not np.any(m):
            out[spec.name] = np.full(L.shape[0], np.inf)
            continue
        ww = w[m]
        if spec.kind == "tracking":
            if F is None:
                out[spec.name] = np.full(L.shape[0], -np.inf)
                continue
            ft = 20 * np.log10(closed_loop.magnitude("tracking", L[:, m], F=F[None, m], xp=np))
            up = 20 * np.log10(np.abs(freqresp_np(spec.upper, ww)))[None]
            lo = 20 * np.log10(np.abs(freqresp_np(spec.lower, ww)))[None]
            margin = np.minimum(up - ft, ft - lo)
        else:
            val = closed_loop.magnitude(spec.kind, L[:, m], P[:, m], G[None, m], xp=np)
            margin = _weight_db(spec, ww)[None] - 20 * np.log10(val)
        out[spec.name] = np.where(np.isfinite(margin), margin, -np.inf).min(axis=1)
    return out


def _stability(L, w) -> dict:
    L = as_np(L)
    n_unst = nyquist_unstable_count(L, float(w.max()) * 10)
    ok = n_unst == 0
    if not (L.dt is None and np.any(np.asarray(L.delay) != 0)):
        ok = ok & stable_by_poles(L)
    mg = margins(L, w)
    return dict(stable=np.asarray(ok, bool), phase_margin_deg=np.asarray(mg["phase_margin_deg"], float),
                gain_margin_db=np.asarray(mg["gain_increase_margin_db"], float),
                disk_margin_alpha=np.asarray(mg["disk_margin_alpha"], float))


def plant_verdicts(plant, controller, prefilter, specs, samples: dict, design_omegas,
                   n_freq: int = 400, loop: SampledLoop | None = None) -> dict:
    """{"continuous": {...}, "sampled": {...} (when ``loop``)} with, per plant of ``samples``:
    ``margins_db`` {spec name: worst margin}, ``stable``, ``phase_margin_deg``, ``gain_margin_db``,
    ``disk_margin_alpha`` and ``passed`` (every spec met and stable)."""
    require_x64("plant_verdicts")
    specs = list(specs)
    P = plant_coeffs_np(plant, samples)
    G = as_np(controller)
    F = None if prefilter is None else as_np(prefilter)
    w = dense_grid(design_omegas, n_freq)
    Pw = freqresp_np(P, w)
    Gw = freqresp_np(G, w)
    Fw = None if F is None else freqresp_np(F, w)
    out = {"continuous": _loop_verdicts(specs, w, Gw[None] * Pw, Pw, Gw, Fw, _series(G, P))}
    if loop is not None:
        Gd, Pd, dly = sampled_loop_parts(G, P, loop)
        wd = dense_grid(design_omegas, n_freq, w_max=0.999 * loop.nyquist_rad_s)
        Pdw = freqresp_np(_series(Pd, dly), wd)
        Gdw = freqresp_np(Gd, wd)
        Fd = None if F is None else sampled_controller(G, loop, F)[1]
        Fdw = None if Fd is None else freqresp_np(Fd, wd)
        out["sampled"] = _loop_verdicts(specs, wd, Gdw[None] * Pdw, Pdw, Gdw, Fdw,
                                        _rational_loop(Gd, _series(Pd, dly)))
    return out


def _loop_verdicts(specs, w, Lw, Pw, Gw, Fw, L) -> dict:
    m = spec_margins_db(specs, w, Lw, Pw, Gw, Fw)
    st = _stability(L, w)
    passed = st["stable"].copy()
    for v in m.values():
        passed &= v >= -TOL_DB
    return dict(margins_db=m, passed=passed, **st)
