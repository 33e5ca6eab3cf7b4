"""Sobol screening of controller candidates: many points against the round's constraints in one
vectorised call, the best few kept as the solver's starts.

``screen`` draws a scrambled Sobol sequence of the controller's *shape* (every ``theta`` entry but
the log-gain) over a box (by default the span of the classical seeds widened by ``pad`` log units
either side, inside the tuner's search box). The gain of each candidate is not sampled: the nominal
loop's phase at a design frequency does not depend on the gain, so every QFT bound there is an
interval condition on 20·log10 k, and :func:`min_bound_gain_db` returns the least gain meeting
all of them (with the solver's margin), or says none does. The candidates of least such gain are
then evaluated on every constraint (the controller-only form: QFT bounds, dense-grid specs with
tracking as the closed-loop spread, nominal stability), in fixed-size jitted chunks, and the best
feasible ones (lowest k_hf, then the least violating) are kept, thinned so that two kept points
differ by at least ``min_distance`` (max-norm in theta). With a prefilter,
``pair_prefilters`` gives each kept controller the prefilter start with the best joint margin.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import qmc

CHUNK = 1024           # candidates per compiled call (one shape: one compilation)
_FWD: dict = {}


def _forward(objective, constraints, key):
    """jit(vmap(theta -> (objective, min over constraints of margin - required)))."""
    if key not in _FWD:
        def one(th, data, req):
            c = constraints(th, data)
            f = objective(th)
            cm = jnp.min(c - req)
            return jnp.where(jnp.isfinite(f), f, jnp.inf), jnp.where(jnp.isfinite(cm), cm, -jnp.inf)
        _FWD[key] = jax.jit(jax.vmap(one, in_axes=(0, None, None)))
    return _FWD[key]


def min_bound_gain_db(structure, data, margin_db: float, n_intervals: int = 4):
    """``fn(theta, data) -> (x, ok)``: x = the least 20·log10 k (dB) for which the nominal loop of
    the controller shape ``theta`` (its log-gain entry ignored) meets every QFT bound of every loop
    in ``data`` (a list of :class:`optimize.constraints.LoopData`) by ``margin_db`` *and* the nominal
    closed loops are stable; ok = whether such a gain was found. Per bound: m >= LO, m <= HI,
    m outside (BLO, BHI), with m = x + 20·log10|L1|; the admissible gains are a union of intervals
    and the left ends of the lowest ``n_intervals`` are tried in order (a gain that passes below
    the stability bound's U-contour meets every bound but can leave the loop unstable)."""
    from optimize.constraints import bounds_at_phase, gain_db
    from optimize.loop import closed_loop_poly, realised_freqresp, stability_margin

    def fn(theta, data):
        th0 = theta.at[0].set(0.0)
        lows, highs, blo, bhi = [], [], [], []
        for lp in data:
            L1 = realised_freqresp(structure, th0, lp.w_design, lp.disc) * lp.Pe0_design
            g = gain_db(L1)[None]
            LO, HI, BLO, BHI = bounds_at_phase(lp.bounds, lp.phase_span, L1)
            lows.append(jnp.max(LO - g))
            highs.append(jnp.min(HI - g))
            real = BHI > BLO
            blo.append(jnp.where(real, BLO - g, jnp.inf).ravel())
            bhi.append(jnp.where(real, BHI - g, -jnp.inf).ravel())
        lo_x, hi_x = jnp.max(jnp.stack(lows)) + margin_db, jnp.min(jnp.stack(highs)) - margin_db
        blo, bhi = jnp.concatenate(blo) - margin_db, jnp.concatenate(bhi) + margin_db

        def step(_, x):     # jump past every forbidden band that contains x (at most one per band)
            inside = (x > blo) & (x < bhi)
            return jnp.maximum(x, jnp.max(jnp.where(inside, bhi, -jnp.inf)))

        def stable(x):
            th = theta.at[0].set(x * jnp.log(10.0) / 20.0)
            return jnp.min(jnp.stack([stability_margin(closed_loop_poly(structure, th, lp.nP, lp.dP, lp.disc),
                                                       lp.disc is not None) for lp in data])) > 0

        best, start = jnp.inf, lo_x
        for _ in range(n_intervals):
            x = jax.lax.fori_loop(0, blo.shape[0], step, start)
            good = jnp.isfinite(x) & (x <= hi_x) & stable(x)
            best = jnp.where(jnp.isinf(best) & good, x, best)
            start = jnp.min(jnp.where(blo >= x, blo, jnp.inf)) + 1e-9     # the next interval
        return best, jnp.isfinite(best)
    return fn


def evaluate_chunked(fwd, theta: np.ndarray, data, required) -> tuple[np.ndarray, np.ndarray]:
    """(objective, worst margin) per row of ``theta``, in ``CHUNK``-row calls (the last padded)."""
    theta = np.asarray(theta, np.float64)
    n = theta.shape[0]
    req = jnp.asarray(np.asarray(required, np.float64))
    fs, cs = [], []
    for i in range(0, n, CHUNK):
        blk = theta[i:i + CHUNK]
        k = blk.shape[0]
        if k < CHUNK:
            blk = np.concatenate([blk, np.repeat(blk[-1:], CHUNK - k, 0)])
        f, c = fwd(jnp.asarray(blk), data, req)
        fs.append(np.asarray(f)[:k])
        cs.append(np.asarray(c)[:k])
    return np.concatenate(fs), np.concatenate(cs)


def screening_box(seeds: np.ndarray, bounds, pad: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The classical seeds' span ± ``pad`` (log units) per entry, inside ``bounds``."""
    lo = np.maximum(np.asarray(bounds[0], float), seeds.min(0) - pad)
    hi = np.minimum(np.asarray(bounds[1], float), seeds.max(0) + pad)
    bad = hi <= lo
    lo[bad], hi[bad] = np.asarray(bounds[0], float)[bad], np.asarray(bounds[1], float)[bad]
    return lo, hi


def sobol_points(lo: np.ndarray, hi: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` scrambled Sobol points in the box (n rounded up to a power of two)."""
    m = int(np.ceil(np.log2(max(n, 2))))
    u = qmc.Sobol(d=lo.size, scramble=True, seed=seed).random_base2(m)
    return lo + u * (hi - lo)


def canonical_order(structure, theta: np.ndarray) -> np.ndarray:
    """Sort the real zeros and the real poles of each row ascending (the same controller: the
    thinning in :func:`select` then sees permuted duplicates as one point)."""
    theta = theta.copy()
    i = 0
    for name, count, per in structure.layout():
        if name in ("real_zeros", "real_poles", "hf_poles") and count > 1:
            theta[:, i:i + count] = np.sort(theta[:, i:i + count], -1)
        i += count * per
    return theta


def select(theta: np.ndarray, f: np.ndarray, c: np.ndarray, keep: int, min_distance: float) -> np.ndarray:
    """Indices of up to ``keep`` points: feasible ones by objective, then infeasible ones by
    margin, skipping any within ``min_distance`` (max-norm) of one already kept."""
    feas = c >= 0
    order = np.concatenate([np.flatnonzero(feas)[np.argsort(f[feas], kind="stable")],
                            np.flatnonzero(~feas)[np.argsort(-c[~feas], kind="stable")]])
    chosen: list[int] = []
    for i in order:
        if len(chosen) >= keep:
            break
        if chosen and np.min(np.max(np.abs(theta[chosen] - theta[i]), -1)) < min_distance:
            continue
        chosen.append(int(i))
    return np.asarray(chosen, int)


_GAIN: dict = {}


def _gain_fn(structure, data, margin_db: float):
    key = (structure, margin_db)
    if key not in _GAIN:
        _GAIN[key] = jax.jit(jax.vmap(min_bound_gain_db(structure, data, margin_db), in_axes=(0, None)))
    return _GAIN[key]


def screen(structure, objective, constraints, key, data, required, box, n: int, seed: int, keep: int,
           margin_db: float, n_full: int = 512, min_distance: float = 0.15) -> dict:
    """Screen ``n`` Sobol controller shapes of ``box`` = (lo, hi) (the log-gain entry first: set
    per shape to its least bound-meeting gain, clipped to the box); the ``n_full`` of least gain
    are evaluated on every constraint. Returns ``theta`` (k, n_params) of the kept points, their
    ``f`` and ``c`` (worst margin - required, dB) and counts."""
    lo, hi = (np.asarray(a, float) for a in box)
    pts = canonical_order(structure, sobol_points(lo, hi, n, seed))
    gfn = _gain_fn(structure, data, margin_db)
    xs, oks = [], []
    for i in range(0, pts.shape[0], 4 * CHUNK):
        blk = pts[i:i + 4 * CHUNK]
        k = blk.shape[0]
        if k < 4 * CHUNK:           # padded: one compiled shape serves every screen size
            blk = np.concatenate([blk, np.repeat(blk[-1:], 4 * CHUNK - k, 0)])
        x, ok = gfn(jnp.asarray(blk), data)
        xs.append(np.asarray(x)[:k])
        oks.append(np.asarray(ok)[:k])
    x, ok = np.concatenate(xs), np.concatenate(oks)
    logk = np.where(np.isfinite(x), x, 0.0) * np.log(10.0) / 20.0
    ok &= (logk >= lo[0]) & (logk <= hi[0])
    pts[:, 0] = np.clip(logk, lo[0], hi[0])
    order = np.argsort(np.where(ok, x, np.inf), kind="stable")[:n_full]
    cand = pts[order]
    fwd = _forward(objective, constraints, key)
    f, c = evaluate_chunked(fwd, cand, data, required)
    idx = select(cand, f, c, keep, min_distance)
    feas = c >= 0
    return {"theta": cand[idx], "f": f[idx], "c": c[idx], "n_screened": int(pts.shape[0]),
            "n_meeting_bounds": int(ok.sum()), "n_evaluated": int(cand.shape[0]),
            "n_feasible": int(feas.sum()),
            "best_feasible_db": float(f[feas].min()) if feas.any() else None,
            "best_margin_db": float(c.max())}


def tracking_band_fn(structure):
    """``fn(theta_c, data) -> [(lo, hi) per loop]``: the band (dB, per dense frequency; ±inf
    where tracking does not apply) a prefilter must keep |F| in for the controller ``theta_c``
    to meet TL <= |F·T_i| <= TU on every template plant: lo = TL - min_i |T_i|, hi = TU - max_i |T_i|."""
    from optimize.loop import realised_freqresp
    from qftjax.linear import closed_loop

    def fn(theta, data):
        out = []
        for lp in data:
            L = realised_freqresp(structure, theta, lp.w_dense, lp.disc)[None] * lp.Pe_dense
            tdb = closed_loop.magnitude_db("tracking", L, xp=jnp)
            lo = jnp.full(lp.w_dense.shape, -jnp.inf)
            hi = jnp.full(lp.w_dense.shape, jnp.inf)
            for kind, mask, wdb in zip(lp.kinds, lp.masks, lp.weights_db):
                if kind == "tracking":
                    lo = jnp.where(mask, wdb[1] - jnp.min(tdb, 0), lo)
                    hi = jnp.where(mask, wdb[0] - jnp.max(tdb, 0), hi)
            out.append((lo, hi))
        return out
    return fn


_PAIR: dict = {}


def pair_prefilters(structure, pf, theta_c: np.ndarray, theta_f: np.ndarray, data,
                    box_f: tuple[np.ndarray, np.ndarray], n: int, seed: int) -> np.ndarray:
    """Joint starts: each controller row of ``theta_c`` with the prefilter, among the starts
    ``theta_f`` and ``n`` Sobol points of ``box_f`` ((lo, hi), :func:`screening_box`), whose |F|
    sits deepest inside that controller's tracking band (:func:`tracking_band_fn`; the worst
    dense frequency counts)."""
    key = (structure, pf)
    if key not in _PAIR:
        band = tracking_band_fn(structure)

        def margins(thc, thf_all, data):       # (n_f,) worst band margin per prefilter
            bands = band(thc, data)
            worst = jnp.full(thf_all.shape[0], jnp.inf)
            for (lo, hi), lp in zip(bands, data):
                wF = lp.w_dense if lp.disc is None else lp.disc.warp(lp.w_dense, jnp)
                Fdb = jax.vmap(lambda t: 20.0 * jnp.log10(jnp.abs(pf.freqresp(t, wF)) + 1e-300))(thf_all)
                m = jnp.minimum(hi[None] - Fdb, Fdb - lo[None])
                worst = jnp.minimum(worst, jnp.min(jnp.where(jnp.isfinite(m), m, jnp.inf), -1))
            return jnp.where(jnp.isnan(worst), -jnp.inf, worst)
        _PAIR[key] = jax.jit(jax.vmap(margins, in_axes=(0, None, None)))
    cand = np.concatenate([np.asarray(theta_f, float), sobol_points(*box_f, n, seed)])
    cand = canonical_order(pf, cand)
    m = np.asarray(_PAIR[key](jnp.asarray(theta_c), jnp.asarray(cand), data))
    return np.concatenate([theta_c, cand[np.argmax(m, -1)]], -1)
