"""QFT bounds: 10 design frequencies x 10,000 template points x 5 spec types x 361 phases,
qftjax (jitted JAX) against a straightforward NumPy implementation of the same algorithm, timed
in the same run."""
from __future__ import annotations

import time

import numpy as np

from qftjax.bounds import BIG_DB, compute_bounds, phase_grid, reduce_template, tracking_grid
from qftjax.linear.tf import tf
from qftjax.plants import UncertainPlant
from qftjax.specs import Spec, Weight
from qftjax.templates import compute_template
from qftjax.uncertainty import ParameterBox

NAME = "bounds_speed"


def problem(n_points: int, n_freq: int = 10):
    box = ParameterBox.from_dict({"k": {"nominal": 34.5, "range": [28.6, 43.5]}, "tau": {"nominal": 0.03, "range": [0.02, 0.04]},
                                  "a": {"nominal": 1.0, "range": [0.5, 2.0]}})
    plant = UncertainPlant.from_expressions(["k*a"], ["tau", "1 + tau*a", "a", "0"], box)
    samples = box.sample(n_points - 1, "uniform", seed=0, include_nominal=True)
    w = np.logspace(-1, 2, n_freq)
    template = compute_template(plant, samples, w)
    specs = [Spec("stability", Weight(1.2)), Spec("output_disturbance", Weight(tf([1.5, 0.0], [1.0, 5.0]))),
             Spec("input_disturbance", Weight(0.05)), Spec("control_effort", Weight(20.0)),
             Spec("tracking", upper=tf([25 / 6, 25.0], [1.0, 8.0, 25.0]), lower=tf([100.0], [1.0, 17.0, 80.0, 100.0]))]
    return template, specs


# ---------------------------------------------------------------- NumPy reference (same algorithm)
def _np_quadratic(a, b, c):
    a = np.where(a == 0, 1e-300, a)
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.maximum(disc, 0))
    q = -0.5 * (b + np.where(b >= 0, sq, -sq))
    q = np.where(q == 0, -1e-300, q)
    ra, rb = q / a, c / q
    r1, r2 = np.minimum(ra, rb), np.maximum(ra, rb)
    pos = a > 0
    lo = np.where(pos, np.maximum(r1, 0), 0.0)
    hi = np.where(pos, r2, np.inf)
    empty = pos & ((disc < 0) | (r2 <= 0))
    band = ~pos & (disc > 0) & (r2 > 0)
    return lo, hi, np.where(band, np.maximum(r1, 0), 0.0), np.where(band, r2, 0.0), empty


def _np_point_spec(kind, rho, theta, pim, W, phases):
    out = np.zeros((4, rho.shape[0], phases.size))
    for k in range(rho.shape[0]):
        xc = np.cos(phases)[:, None] * np.cos(theta[k])[None] - np.sin(phases)[:, None] * np.sin(theta[k])[None]
        W2 = W[k] ** 2
        pk = pim[k][None]
        if kind == "stability":
            a, b, c = 1 - W2 + 0 * xc, -2 * W2 * xc, -W2 + 0 * xc
        elif kind == "output_disturbance":
            a, b, c = -W2 + 0 * xc, -2 * W2 * xc, 1 - W2 + 0 * xc
        elif kind == "input_disturbance":
            a, b, c = -W2 + 0 * xc, -2 * W2 * xc, pk ** 2 - W2 + 0 * xc
        else:
            a, b, c = 1 / pk ** 2 - W2 + 0 * xc, -2 * W2 * xc, -W2 + 0 * xc
        lo, hi, blo, bhi, empty = _np_quadratic(a, b, c)
        inv_r = 1.0 / rho[k][None]
        with np.errstate(invalid="ignore"):
            LO = np.max(np.where(empty, np.inf, lo * inv_r), -1)
            HI = np.min(np.where(empty, 0.0, hi * inv_r), -1)
            has = bhi > 0
            BLO = np.min(np.where(has, blo * inv_r, np.inf), -1)
            BHI = np.max(np.where(has, bhi * inv_r, 0.0), -1)

        def db(x):
            ok = (x > 0) & np.isfinite(x)
            with np.errstate(divide="ignore"):
                return np.where(ok, 20 * np.log10(np.where(ok, x, 1.0)), np.where(x <= 0, -BIG_DB, BIG_DB))
        nb = ~(BLO < BHI)
        out[:, k] = db(LO), db(HI), np.where(nb, -BIG_DB, db(BLO)), np.where(nb, -BIG_DB, db(BHI))
    return out


def _np_violation(r, c, d2, mag):
    x = mag[..., None] * r
    t2 = x * x / np.maximum(1 + 2 * x * c + x * x, 1e-300)
    return t2.max(-1) - d2 * t2.min(-1)


def _np_tracking(rm, th, delta, phases, grid, n_bisect=22):
    K, G = rm.shape[0], grid.shape[1]
    out = np.zeros((4, K, phases.size))
    for k in range(K):
        r = 10 ** (rm[k] / 20)
        c = np.cos(phases)[:, None] * np.cos(th[k])[None] - np.sin(phases)[:, None] * np.sin(th[k])[None]
        d2 = 10 ** (delta[k] / 10)
        viol = _np_violation(r[None, None], c[:, None, :], d2, 10 ** (grid[k] / 20)[None, :])
        ok = viol <= 0
        any_ok = ok.any(1)
        first = ok.argmax(1)
        last = G - 1 - ok[:, ::-1].argmax(1)
        idx = np.arange(G)
        bad = (idx >= first[:, None]) & (idx <= last[:, None]) & ~ok
        has_band = bad.any(1)
        bf, bl = bad.argmax(1), G - 1 - bad[:, ::-1].argmax(1)
        f = lambda m: _np_violation(r[None], c, d2, 10 ** (m / 20))
        g = lambda i: grid[k][np.clip(i, 0, G - 1)]

        def bisect(a, b, a_bad):
            for _ in range(n_bisect):
                mid = 0.5 * (a + b)
                mv = (f(mid) > 0) == a_bad
                a, b = np.where(mv, mid, a), np.where(mv, b, mid)
            return np.where(a_bad, b, a)
        t_, f_ = np.ones(phases.size, bool), np.zeros(phases.size, bool)
        lo = np.where(first > 0, bisect(g(first - 1), g(first), t_), -BIG_DB)
        hi = np.where(last < G - 1, bisect(g(last), g(last + 1), f_), BIG_DB)
        blo = bisect(g(bf - 1), g(bf), f_)
        bhi = bisect(g(bl), g(bl + 1), t_)
        out[:, k] = (np.where(any_ok, lo, BIG_DB), np.where(any_ok, hi, -BIG_DB),
                     np.where(has_band & any_ok, blo, -BIG_DB), np.where(has_band & any_ok, bhi, -BIG_DB))
    return out


def numpy_bounds(template, specs, phases_deg, max_tracking_points=128, step_db=0.5, max_points=512):
    """NumPy implementation of :func:`qftjax.bounds.compute_bounds` (before normalisation)."""
    rel = template.relative
    rho, theta, pim = np.abs(rel), np.angle(rel), np.abs(template.points)
    pk = reduce_template(rel, max_points)
    prho, ptheta, ppim = (np.take_along_axis(a, pk, 1) for a in (rho, theta, pim))
    ph = np.radians(phases_deg)
    res = []
    for s in specs:
        if s.kind == "tracking":
            keep = reduce_template(rel, max_tracking_points)
            rm = np.take_along_axis(20 * np.log10(rho), keep, 1)
            th = np.take_along_axis(theta, keep, 1)
            delta = 20 * np.log10(s.weight_at(template.omegas))
            res.append(_np_tracking(rm, th, delta, ph, tracking_grid(rm, delta, step_db)))
        else:
            res.append(_np_point_spec(s.kind, prho, ptheta, ppim, s.weight_at(template.omegas), ph))
    return np.stack(res, 1)  # (4, S, K, P)


def _time(fn, repeat):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run(quick: bool = False) -> dict:
    n_points = 2000 if quick else 10_000
    template, specs = problem(n_points)
    phases = phase_grid(1.0)
    t0 = time.perf_counter()
    ours = compute_bounds(template, specs, phases)
    first_call = time.perf_counter() - t0
    t_ours = _time(lambda: compute_bounds(template, specs, phases), 3)
    t0 = time.perf_counter()
    ref = numpy_bounds(template, specs, phases)
    t_np = time.perf_counter() - t0
    from qftjax.bounds import _normalise
    ref_n = np.stack(_normalise(*ref))
    ours_a = np.stack([ours.lo_db, ours.hi_db, ours.band_lo_db, ours.band_hi_db])
    finite = (np.abs(ref_n) < BIG_DB) | (np.abs(ours_a) < BIG_DB)
    max_diff = float(np.max(np.abs(np.where(finite, ours_a - ref_n, 0.0))))
    ratio = t_np / t_ours
    t_exact = _time(lambda: compute_bounds(template, specs, phases, max_points=None), 1)
    t_np_exact = _time(lambda: numpy_bounds(template, specs, phases, max_points=n_points), 1)
    return {
        "size": {"design_frequencies": len(template.omegas), "template_points": int(template.points.shape[1]),
                 "spec_types": len(specs), "phases": int(phases.size)},
        "qftjax_s": t_ours, "qftjax_first_call_including_compile_s": first_call, "numpy_reference_s": t_np,
        "speedup_vs_numpy": ratio, "max_abs_difference_db": max_diff,
        "every_point_variant": {"note": "max_points=None: no outline reduction for the per-point specs",
                                "qftjax_s": t_exact, "numpy_reference_s": t_np_exact,
                                "speedup_vs_numpy": t_np_exact / t_exact},
        "targets": {"qftjax_s_below": 1.0, "speedup_at_least": 20.0},
        "met": {"time": bool(t_ours < 1.0), "speedup": bool(ratio >= 20.0)},
        "summary": f"qftjax {t_ours:.3f} s vs NumPy {t_np:.2f} s: {ratio:.1f}x (max |diff| {max_diff:.2e} dB)",
    }


if __name__ == "__main__":
    import json
    print(json.dumps(run(quick=True), indent=1))
