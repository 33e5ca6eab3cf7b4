"""Per-plant verdicts of a QFT design: every spec, closed-loop stability and margins, for the
continuous loop and the flown sampled loop, as arrays over the plants (for Monte Carlo
certification, where each sampled plant passes or fails on its own).

Same checks and grids as :func:`qftjax.verify.verify` (which reports the worst plant); a margin
is in dB, positive = met.
"""
from __future__ import annotations

import numpy as np

from qftjax import require_x64
from qftjax.linear.freqresp import freqresp_np, rational_loop, series
from qftjax.linear.margins import as_np, member_blocks
from qftjax.linear.realisation import sampled_controller, sampled_loop_parts
from qftjax.loop import SampledLoop
from qftjax.verify import SpecGrid, concat_spec_margins, dense_grid, loop_per_plant, plant_coeffs_np

TOL_DB = 1e-9


def spec_margins_db(specs, w, L, P, G, F) -> dict:
    """Worst margin (dB) of each spec over ``w`` for each plant: {name: (n_plants,)}."""
    grid = SpecGrid(specs, w, G, F)
    n = L.shape[0]
    parts = [grid.margins(L[sl], P[sl]) for sl in member_blocks(n, w.size)] or [grid.margins(L, P)]
    return _margins_by_name(grid, concat_spec_margins(parts), n)


def _margins_by_name(grid, per_spec, n) -> dict:
    out = {}
    for (spec, sel, _), r in zip(grid.rows, per_spec):
        if sel is None:
            out[spec.name] = np.full(n, np.inf)
        elif isinstance(sel, str):               # tracking without a prefilter
            out[spec.name] = np.full(n, -np.inf)
        else:
            out[spec.name] = r[0]
    return out


def plant_verdicts(plant, controller, prefilter, specs, samples: dict, design_omegas,
                   n_freq: int = 400, loop: SampledLoop | None = None, *,
                   nyquist_cross_check: bool = False) -> dict:
    """{"continuous": {...}, "sampled": {...} (when ``loop``)} with, per plant of ``samples``:
    ``margins_db`` {spec name: worst margin}, ``stable``, ``phase_margin_deg``, ``gain_margin_db``,
    ``disk_margin_alpha`` and ``passed`` (every spec met and stable); ``stability_method`` as
    :func:`qftjax.verify.stability_method` (``nyquist_cross_check`` as in ``verify``)."""
    require_x64("plant_verdicts")
    specs = list(specs)
    P = plant_coeffs_np(plant, samples)
    G = as_np(controller)
    F = None if prefilter is None else as_np(prefilter)
    w = dense_grid(design_omegas, n_freq)
    Gw = freqresp_np(G, w)
    Fw = None if F is None else freqresp_np(F, w)
    out = {"continuous": _loop_verdicts(specs, w, P, Gw, Fw, series(G, P), nyquist_cross_check)}
    if loop is not None:
        Gd, Pd, dly = sampled_loop_parts(G, P, loop)
        wd = dense_grid(design_omegas, n_freq, w_max=0.999 * loop.nyquist_rad_s)
        Gdw = freqresp_np(Gd, wd)
        Fd = None if F is None else sampled_controller(G, loop, F)[1]
        Fdw = None if Fd is None else freqresp_np(Fd, wd)
        Pl = series(Pd, dly)
        out["sampled"] = _loop_verdicts(specs, wd, Pl, Gdw, Fdw, rational_loop(Gd, Pl), nyquist_cross_check)
    return out


def _loop_verdicts(specs, w, P, Gw, Fw, L, nyquist_cross_check) -> dict:
    pp = loop_per_plant(specs, w, P, Gw, Fw, L, nyquist_cross_check=nyquist_cross_check)
    n = pp["stability"]["stable"].size
    m = _margins_by_name(pp["grid"], pp["specs"], n)
    mg = pp["margins"]
    st = pp["stability"]
    passed = st["stable"].copy()
    for v in m.values():
        passed &= v >= -TOL_DB
    return {"margins_db": m, "passed": passed, "stable": st["stable"],
            "phase_margin_deg": np.asarray(mg["phase_margin_deg"], float),
            "gain_margin_db": np.asarray(mg["gain_increase_margin_db"], float),
            "disk_margin_alpha": np.asarray(mg["disk_margin_alpha"], float),
            "stability_method": st["method"]}
