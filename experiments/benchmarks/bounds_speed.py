"""QFT bounds: 10 design frequencies x 10,000 template points x 5 spec types x 361 phases,
qftjax (jitted JAX) against a straightforward NumPy implementation of the same algorithm (the
exact pair tracking bound included), timed in the same run, plus plain-Python per-phase,
per-point loops of the textbook algorithm timed on a subsample and extrapolated."""
from __future__ import annotations

import time

import numpy as np

from qftjax.bounds import BIG_DB, compute_bounds, phase_grid, reduce_template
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
    """Per-point spec of :func:`qftjax.bounds._point_kernel` in NumPy (same closed form, same
    reductions; the template points passed in are already de-duplicated)."""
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


def _np_tracking(r, th, delta, phases, chunk=16):
    """Exact pair algorithm of :func:`qftjax.bounds.tracking_bounds` in NumPy: the same reduced
    pair set (distinct points × hull candidates of the inverted template, built by the same
    host code :func:`qftjax.bounds.tracking_pairs`), the same root formulas, lower-component
    growth and band hull; per frequency, phases in chunks, pairs vectorised."""
    from qftjax.bounds import EDGE_REL, tracking_pairs
    K, P = r.shape[0], phases.size
    d2 = 10 ** (delta / 10)
    feasible = d2 > 1
    d2 = np.where(feasible, d2, 2.0)
    ai, bi, aj, bj, E = tracking_pairs(r, th, d2)
    out = np.zeros((4, K, P))
    for k in range(K):
        if not feasible[k]:
            out[:, k] = BIG_DB, -BIG_DB, -BIG_DB, -BIG_DB
            continue
        for p0 in range(0, P, chunk):
            cp, sp = np.cos(phases[p0:p0 + chunk])[:, None], np.sin(phases[p0:p0 + chunk])[:, None]
            gi, gj = cp * ai[k] - sp * bi[k], cp * aj[k] - sp * bj[k]
            b = gj[:, None, :] - gi[:, :, None]
            disc = b * b + E[k]
            sq = np.sqrt(np.maximum(disc, 0))
            pos = b >= 0
            t = b + np.where(pos, sq, -sq)
            t[t == 0] = 1.0
            o = -E[k] / t
            s1, s2 = np.where(pos, o, t), np.where(pos, t, o)
            has = (disc > 0) & (s2 > 0)
            r1 = np.where(has, s1, np.inf).reshape(len(cp), -1)
            r2 = np.where(has, s2, 0.0).reshape(len(cp), -1)
            lo = np.zeros(len(cp))
            while True:
                new = np.max(np.where(r1 <= lo[:, None], r2, lo[:, None]), 1)
                if np.all(new <= lo):
                    break
                lo = new
            rest = r1 > lo[:, None]
            st = np.where(rest, r1, np.inf).min(1) / (d2[k] - 1)
            en = np.where(rest, r2, 0).max(1) / (d2[k] - 1)
            lo = lo / (d2[k] - 1)
            band = en > 0
            with np.errstate(divide="ignore"):
                out[0, k, p0:p0 + chunk] = np.where(lo > 0, 20 * np.log10(np.where(lo > 0, lo, 1) * (1 + EDGE_REL)), -BIG_DB)
                out[1, k, p0:p0 + chunk] = BIG_DB
                out[2, k, p0:p0 + chunk] = np.where(band, 20 * np.log10(np.where(band, st, 1) * (1 - EDGE_REL)), -BIG_DB)
                out[3, k, p0:p0 + chunk] = np.where(band, 20 * np.log10(np.where(band, en, 1) * (1 + EDGE_REL)), -BIG_DB)
    return out


def numpy_bounds(template, specs, phases_deg, max_tracking_points=128, max_points=512):
    """NumPy implementation of :func:`qftjax.bounds.compute_bounds` (before normalisation), same
    algorithm: outline reduction, repeated points dropped (exact), reduced tracking pair set."""
    from qftjax.bounds import unique_padded
    rel = template.relative
    rho, theta, pim = np.abs(rel), np.angle(rel), np.abs(template.points)
    pk = unique_padded(reduce_template(rel, max_points))
    prho, ptheta, ppim = (np.take_along_axis(a, pk, 1) for a in (rho, theta, pim))
    ph = np.radians(phases_deg)
    res = []
    for s in specs:
        if s.kind == "tracking":
            keep = reduce_template(rel, max_tracking_points)
            r = np.take_along_axis(rho, keep, 1)
            th = np.take_along_axis(theta, keep, 1)
            delta = 20 * np.log10(s.weight_at(template.omegas))
            res.append(_np_tracking(r, th, delta, ph))
        else:
            res.append(_np_point_spec(s.kind, prho, ptheta, ppim, s.weight_at(template.omegas), ph))
    return np.stack(res, 1)  # (4, S, K, P)


# ------------------------------------------- textbook per-phase, per-point loops (QFT2-style)
def _loop_point_spec(kind, rho, theta, pim, W, phases):
    """Plain-Python per-phase, per-point loop (the published textbook algorithm: one scalar
    quadratic per template point, intersected as the loop goes), one frequency."""
    import math
    out = []
    W2 = W * W
    for phi in phases:
        lo, hi, blo, bhi = 0.0, math.inf, math.inf, 0.0
        for r, t, pm in zip(rho, theta, pim):
            xc = math.cos(phi + t)
            a, b, c = {"stability": (1 - W2, -2 * W2 * xc, -W2), "output_disturbance": (-W2, -2 * W2 * xc, 1 - W2),
                       "input_disturbance": (-W2, -2 * W2 * xc, pm * pm - W2),
                       "control_effort": (1 / (pm * pm) - W2, -2 * W2 * xc, -W2)}[kind]
            disc = b * b - 4 * a * c
            if disc < 0:
                if a > 0:
                    lo, hi = math.inf, 0.0
                continue
            sq = math.sqrt(disc)
            r1, r2 = sorted(((-b - sq) / (2 * a), (-b + sq) / (2 * a)))
            if a > 0:
                lo, hi = max(lo, max(r1, 0) / r), min(hi, r2 / r)
            elif r2 > 0:
                blo, bhi = min(blo, max(r1, 0) / r), max(bhi, r2 / r)
        out.append((lo, hi, blo, bhi))
    return out


def _loop_tracking(rm, th, delta_db, phases):
    """Plain-Python per-phase, per-pair loop of the exact tracking bound (O(N²) per phase)."""
    import math
    d2 = 10 ** (delta_db / 10)
    r = [10 ** (m / 20) for m in rm]
    out = []
    for phi in phases:
        c = [math.cos(phi + t) for t in th]
        iv = []
        for i in range(len(r)):
            for j in range(len(r)):
                na = r[i] ** 2 * r[j] ** 2 * (d2 - 1)
                b = 2 * r[i] * r[j] * (r[i] * c[j] - d2 * r[j] * c[i])
                cc = r[i] ** 2 - d2 * r[j] ** 2
                disc = b * b + 4 * na * cc
                if disc > 0:
                    sq = math.sqrt(disc)
                    r1, r2 = (b - sq) / (2 * na), (b + sq) / (2 * na)
                    if r2 > 0:
                        iv.append((r1, r2))
        iv.sort()
        lo = 0.0
        for a, b in iv:
            if a <= lo:
                lo = max(lo, b)
        rest = [(a, b) for a, b in iv if a > lo]
        out.append((lo, min((a for a, _ in rest), default=math.inf), max((b for _, b in rest), default=0.0)))
    return out


def textbook_loop_estimate(template, specs, phases_deg, n_points=300, n_phases=37, n_track=24):
    """Time the per-point / per-pair loops on a subsample (one frequency) and extrapolate
    linearly in points x phases x frequencies (per-point specs) and in pairs (tracking)."""
    rel = template.relative[:1]
    K, N = template.points.shape
    P = len(phases_deg)
    ph = np.radians(np.linspace(phases_deg[0], phases_deg[-1], n_phases))
    idx = np.linspace(0, N - 1, n_points).astype(int)
    rho, theta, pim = np.abs(rel[0, idx]), np.angle(rel[0, idx]), np.abs(template.points[0, idx])
    per_spec = {}
    for s in specs:
        t0 = time.perf_counter()
        if s.kind == "tracking":
            tid = np.linspace(0, N - 1, n_track).astype(int)
            _loop_tracking(20 * np.log10(np.abs(rel[0, tid])), np.angle(rel[0, tid]),
                           float(20 * np.log10(s.weight_at(template.omegas[:1])[0])), ph)
            dt = time.perf_counter() - t0
            per_pair = dt / (n_phases * n_track ** 2)
            per_spec[s.kind] = {"measured_s": dt, "subsample": f"{n_track} points ({n_track ** 2} pairs) x {n_phases} phases x 1 frequency",
                                "extrapolated_128_outline_points_s": per_pair * 128 ** 2 * P * K,
                                "extrapolated_all_points_s": per_pair * N ** 2 * P * K}
        else:
            _loop_point_spec(s.kind, rho, theta, pim, float(s.weight_at(template.omegas[:1])[0]), ph)
            dt = time.perf_counter() - t0
            per = dt / (n_phases * n_points)
            per_spec[s.kind] = {"measured_s": dt, "subsample": f"{n_points} points x {n_phases} phases x 1 frequency",
                                "extrapolated_all_points_s": per * N * P * K}
    return per_spec


def _unreduced_tracking_difference(template, specs, phases, ours):
    """Max |difference| (dB, where finite) of the reduced tracking bounds from the unreduced
    all-pairs computation on the same outline points, and whether the finite/infinite pattern
    is the same."""
    import jax.numpy as jnp

    from qftjax.bounds import normalise_bands, tracking_bounds_dense
    rel = template.relative
    out = {}
    for s, spec in enumerate(specs):
        if spec.kind != "tracking":
            continue
        keep = reduce_template(rel, 128)
        rm = np.take_along_axis(20 * np.log10(np.abs(rel)), keep, 1)
        th = np.take_along_axis(np.angle(rel), keep, 1)
        delta = 20 * np.log10(spec.weight_at(template.omegas))
        t0 = time.perf_counter()
        dense = [np.asarray(o)[None] for o in tracking_bounds_dense(jnp.asarray(rm), jnp.asarray(th), jnp.asarray(delta),
                                                                    jnp.asarray(spec.applies(template.omegas)),
                                                                    jnp.asarray(np.radians(phases)))]
        t_dense = time.perf_counter() - t0
        dense = np.concatenate(normalise_bands(*dense))
        mine = np.stack([ours.lo_db[s], ours.hi_db[s], ours.band_lo_db[s], ours.band_hi_db[s]])
        fin = (np.abs(dense) < BIG_DB) | (np.abs(mine) < BIG_DB)
        out[spec.name] = {"max_abs_difference_db": float(np.max(np.abs(np.where(fin, mine - dense, 0.0)))),
                          "same_finite_pattern": bool(np.array_equal(np.abs(dense) < BIG_DB, np.abs(mine) < BIG_DB)),
                          "unreduced_first_call_s": t_dense}
    return out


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
    t_ours = _time(lambda: compute_bounds(template, specs, phases), 5)
    t0 = time.perf_counter()
    ref = numpy_bounds(template, specs, phases)
    t_np = time.perf_counter() - t0
    from qftjax.bounds import normalise_bands
    ref_n = np.stack(normalise_bands(*ref))
    ours_a = np.stack([ours.lo_db, ours.hi_db, ours.band_lo_db, ours.band_hi_db])
    finite = (np.abs(ref_n) < BIG_DB) | (np.abs(ours_a) < BIG_DB)
    max_diff = float(np.max(np.abs(np.where(finite, ours_a - ref_n, 0.0))))
    ratio = t_np / t_ours
    t_exact = _time(lambda: compute_bounds(template, specs, phases, max_points=None), 1)
    t_np_exact = _time(lambda: numpy_bounds(template, specs, phases, max_points=n_points), 1)
    track = [s for s in specs if s.kind == "tracking"]
    compute_bounds(template, track, phases)
    t_track = _time(lambda: compute_bounds(template, track, phases), 3)
    unreduced = _unreduced_tracking_difference(template, specs, phases, ours)
    loops = textbook_loop_estimate(template, specs, phases)
    loop_point = sum(v["extrapolated_all_points_s"] for k, v in loops.items() if k != "tracking")
    loop_track = loops["tracking"]["extrapolated_128_outline_points_s"]
    tol = 1e-6
    assert max_diff <= tol, f"qftjax and the NumPy reference differ by {max_diff:.3g} dB"
    return {
        "size": {"design_frequencies": len(template.omegas), "template_points": int(template.points.shape[1]),
                 "spec_types": len(specs), "phases": int(phases.size),
                 "tracking_points_used": int(ours.meta["n_points_used"]["tracking"]),
                 "per_point_spec_points_used": int(ours.meta["n_points_used"]["per_point_specs"])},
        "tracking_algorithm": ("exact ordered-pair quadratics (no magnitude scan); pairs restricted exactly to "
                               "distinct outline points x hull candidates of the inverted template (the only "
                               "possible min-|T| points), O(R*H) per phase instead of O(R^2)"),
        "note": ("The NumPy reference implements the same algorithm as qftjax: outline reduction, repeated points "
                 "dropped (exact), and the reduced tracking pair set built by the same host code "
                 "(qftjax.bounds.tracking_pairs). tracking_vs_unreduced compares the reduced tracking bound "
                 "with the unreduced R^2-pair computation (qftjax.bounds.tracking_bounds_dense)."),
        "tracking_vs_unreduced": unreduced,
        "qftjax_s": t_ours, "qftjax_tracking_only_s": t_track,
        "qftjax_first_call_including_compile_s": first_call, "numpy_reference_s": t_np,
        "speedup_vs_numpy": ratio, "max_abs_difference_db": max_diff, "agreement_tolerance_db": tol,
        "agree": bool(max_diff <= tol),
        "every_point_variant": {"note": "max_points=None: no outline reduction for the per-point specs",
                                "qftjax_s": t_exact, "numpy_reference_s": t_np_exact,
                                "speedup_vs_numpy": t_np_exact / t_exact},
        "textbook_loops": {
            "note": ("plain-Python per-phase, per-point (per-pair for tracking) loops of the same closed forms, "
                     "timed on a subsample and EXTRAPOLATED linearly (not run at full size)"),
            "per_spec": loops,
            "extrapolated_point_specs_all_points_s": loop_point,
            "extrapolated_tracking_128_points_s": loop_track,
            "extrapolated_total_s": loop_point + loop_track,
            "speedup_vs_extrapolated_loops": (loop_point + loop_track) / t_ours},
        "qft2_octave_published": {
            "note": "QFT2 toolbox (Octave) cost as quoted in issue 10: about 15 s per non-tracking spec at 1e4 "
                    "points and 361 phases, tracking O(N^2); NOT measured here (no Octave)",
            "per_non_tracking_spec_s": 15.0},
        "targets": {"qftjax_s_below": 0.5, "speedup_at_least": 20.0},
        "met": {"time": bool(t_ours < 0.5), "speedup": bool(ratio >= 20.0)},
        "summary": (f"qftjax {t_ours:.3f} s (tracking {t_track:.3f} s) vs NumPy {t_np:.2f} s: {ratio:.1f}x "
                    f"(max |diff| {max_diff:.2e} dB); textbook loops extrapolated {loop_point + loop_track:.0f} s"),
    }


if __name__ == "__main__":
    import json
    print(json.dumps(run(quick=True), indent=1))
