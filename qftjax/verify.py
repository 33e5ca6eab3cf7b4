"""Classical verification of a QFT design over a dense frequency grid and every plant.

The verifier recomputes everything from the plant set, the controller G and the prefilter F: it
never looks at a tuner's loss. Checks: every spec on a dense log grid for every plant; closed-loop
stability (characteristic-polynomial roots for rational loops, a Nyquist count for a continuous
loop with a delay, and optionally both: :func:`stability_method`); gain, phase and disk margins;
step responses of F·L/(1+L) against the TU/TL step envelope; and the same on the sampled loop
(Tustin controller, ZOH plant, computation delay) when asked. The plants x frequencies work runs
in blocks of plants (:func:`loop_per_plant`), in real arithmetic on squared magnitudes where it
can.

The loop checked is described by a :class:`qftjax.loop.SampledLoop` (the flown loop, every
field honoured). Everything after the plant coefficients is NumPy/SciPy, through the shared
kernels of :mod:`qftjax.linear.kernels` run with ``xp=numpy`` and the frequency responses of
:mod:`qftjax.linear.freqresp`: a verifier built from eager JAX
operations paid one XLA compilation per operation and shape, seconds per call in a fresh process.
The plant coefficients come from one jitted evaluation of the plant's expressions
per batch-size bucket (:func:`plant_coeffs_np`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from qftjax import require_x64
from qftjax.errors import QFTInputError
from qftjax.linear.freqresp import freqresp_np, rational_loop, series, unity_feedback
from qftjax.linear.kernels import powers_of, roots, trim
from qftjax.linear.margins import (
    MarginAccumulator,
    NpTF,
    as_np,
    eval_on_grid,
    grid_points,
    margins,
    member_blocks,
    nyquist_unstable_count,
    stable_by_poles,
    take_members,
)
from qftjax.linear.realisation import sampled_controller, sampled_loop_parts
from qftjax.linear.tf import TransferFunction
from qftjax.linear.timeresp import STEP_TOL, loop_step_response, settle_horizon, step_response
from qftjax.loop import SampledLoop
from qftjax.plants import UncertainPlant
from qftjax.specs import Spec, weight_db
from qftjax.uncertainty import bucket_size, concat_samples, n_samples

# ----------------------------------------------------------------------------- NumPy kernels
_PLANT_FNS: dict = {}


def plant_coeffs_np(plant: UncertainPlant, samples: dict) -> NpTF:
    """(num, den, delay) of ``plant`` for the ``samples`` as NumPy arrays, from one jitted
    evaluation of the plant per padded batch size (cached per plant function: plants that differ
    only in their box share it)."""
    import jax

    names = list(samples)
    n = n_samples(samples)
    nb = bucket_size(n)
    key = (plant.evaluation_key(), tuple(names))
    if key not in _PLANT_FNS:
        def fn(p):
            t = plant.tf(p)
            import jax.numpy as jnp
            return t.num, t.den, jnp.broadcast_to(jnp.asarray(t.delay, float), t.num.shape[:-1])
        _PLANT_FNS[key] = (plant, jax.jit(fn))
    fn = _PLANT_FNS[key][1]
    padded = {k: np.concatenate([np.asarray(v, float), np.repeat(np.asarray(v, float)[:1], nb - n)])
              for k, v in samples.items()}
    num, den, delay = (np.asarray(a)[:n] for a in fn(padded))
    return NpTF(trim(num, np), trim(den, np), delay, None)



@dataclass
class VerificationResult:
    passed: bool
    specs: list[dict]
    stability: dict
    step: dict | None
    n_plants_checked: int
    n_frequencies_checked: int
    frequency_range_rad_s: tuple[float, float]
    discrete: "VerificationResult | None" = None
    loop: str = "continuous"
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        out = {"passed": self.passed, "loop": self.loop, "specs": self.specs, "stability": self.stability,
               "step_envelope": self.step, "n_plants_checked": self.n_plants_checked,
               "n_frequencies_checked": self.n_frequencies_checked,
               "frequency_range_rad_s": list(self.frequency_range_rad_s), **self.extra}
        if self.discrete is not None:
            out["discrete"] = self.discrete.to_json()
            out["passed_continuous"] = self.passed
            out["passed"] = bool(self.passed and self.discrete.passed)
        return out


def dense_grid(design_omegas, n: int = 400, decades_beyond: float = 2.0, w_max: float | None = None) -> np.ndarray:
    """Log grid spanning ``decades_beyond`` decades either side of the design frequencies,
    with the design frequencies themselves included."""
    if n < 2:
        raise QFTInputError("verification.n_frequencies", n, "at least 2")
    w = np.asarray(design_omegas, float)
    lo, hi = np.log10(w.min()) - decades_beyond, np.log10(w.max()) + decades_beyond
    grid = np.logspace(lo, hi, n)
    if w_max is not None:
        grid = grid[grid < w_max]
        w = w[w < w_max]
    return np.unique(np.concatenate([grid, w]))


def verification_samples(plant: UncertainPlant, template_samples: dict, n_random: int, seed: int) -> dict:
    """Template plants first, then ``n_random`` fresh uniform draws (seed offset from templates)."""
    if n_random == 0:
        return {k: np.asarray(v) for k, v in template_samples.items()}
    fresh = plant.box.sample(n_random, "uniform", seed=seed + 7919)
    return concat_samples(template_samples, fresh)


def _db(re, im) -> np.ndarray:
    """20·log10|re + j·im| from the squared magnitude (real arithmetic); entries whose square
    under- or overflows are recomputed from |.| itself."""
    x2 = re * re
    x2 += im * im
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 10.0 * np.log10(x2)
        if not (np.min(x2, initial=np.inf) > 1e-300 and np.max(x2, initial=0.0) < 1e300):
            bad = ~((x2 > 1e-300) & (x2 < 1e300))
            out[bad] = 20.0 * np.log10(np.hypot(np.broadcast_to(re, x2.shape)[bad], np.broadcast_to(im, x2.shape)[bad]))
    return out


def _cdb(z) -> np.ndarray:
    z = np.asarray(z)
    return _db(z.real, z.imag)


class SpecGrid:
    """The plant-independent part of every spec's check on a grid ``w``: the frequencies it
    applies to (a slice where contiguous) and its bound in dB there; :meth:`margins` then gives
    each plant's worst margin (and where) from a block of loop responses."""

    def __init__(self, specs, w, Gw, Fw):
        self.rows = []
        for spec in specs:
            m = spec.applies(w)
            if not np.any(m):
                self.rows.append((spec, None, None))
                continue
            idx = np.flatnonzero(m)
            sel = slice(int(idx[0]), int(idx[-1]) + 1) if idx[-1] - idx[0] + 1 == idx.size else idx
            ww = w[m]
            if spec.kind == "tracking":
                if Fw is None:
                    self.rows.append((spec, "no_prefilter", None))
                    continue
                bound = (_cdb(freqresp_np(spec.upper, ww)), _cdb(freqresp_np(spec.lower, ww)), _cdb(Fw[sel]))
            elif spec.kind == "control_effort":
                bound = (weight_db(spec, ww), _cdb(Gw[sel]))
            else:
                bound = (weight_db(spec, ww),)
            self.rows.append((spec, sel, bound))
        self.need_l = any(s.kind in ("stability", "tracking") for s, sel, _ in self.rows if sel is not None)
        self.need_p = any(s.kind == "input_disturbance" for s, sel, _ in self.rows if sel is not None)

    def margins(self, Lw, Pw) -> list:
        """Per spec: None (no frequency), "no_prefilter", or (worst margin (n,), its index into
        the spec's frequencies (n,)) for the plants of the block ``Lw``, ``Pw`` (n, F)."""
        re, im = Lw.real, Lw.imag
        one_l = _db(1.0 + re, im)                       # 20 log10 |1 + L|
        l_db = _db(re, im) if self.need_l else None
        p_db = _cdb(Pw) if self.need_p else None
        out: list[str | tuple[np.ndarray, np.ndarray] | None] = []
        for spec, sel, bound in self.rows:
            if sel is None or isinstance(sel, str):
                out.append(sel)
                continue
            d1 = one_l[:, sel]
            if spec.kind == "tracking":
                up, lo, f_db = bound
                assert l_db is not None  # need_l: a tracking spec
                ft = l_db[:, sel] - d1
                ft += f_db[None]                           # 20 log10 |F L / (1 + L)|
                margin = np.minimum(up[None] - ft, ft - lo[None])
            elif spec.kind == "stability":
                assert l_db is not None  # need_l: a stability spec
                margin = bound[0][None] - (l_db[:, sel] - d1)
            elif spec.kind == "output_disturbance":
                margin = bound[0][None] + d1
            elif spec.kind == "input_disturbance":
                assert p_db is not None  # need_p: an input-disturbance spec
                margin = bound[0][None] - (p_db[:, sel] - d1)
            elif spec.kind == "control_effort":
                margin = bound[0][None] - (bound[1][None] - d1)
            else:
                raise ValueError(f"unknown spec kind {spec.kind!r}")
            margin[~np.isfinite(margin)] = -np.inf
            j = np.argmin(margin, axis=1)
            out.append((margin[np.arange(margin.shape[0]), j], j))
        return out


def _spec_summary(grid: SpecGrid, w, per_plant: list, samples) -> list[dict]:
    """The verifier's report of every spec from the per-plant worst margins ``per_plant``
    (:meth:`SpecGrid.margins` over all plants): the worst plant and frequency, and how many
    plants violate it."""
    out = []
    names = list(samples)
    for (spec, sel, _), r in zip(grid.rows, per_plant):
        if sel is None:
            out.append({"name": spec.name, "type": spec.kind, "passed": True, "worst_margin_db": None,
                        "worst_frequency_rad_s": None, "worst_plant": None, "n_violating_plants": 0,
                        "note": "no checked frequency inside the spec's range"})
            continue
        if isinstance(sel, str):
            out.append({"name": spec.name, "type": spec.kind, "passed": False, "worst_margin_db": None,
                        "worst_frequency_rad_s": None, "worst_plant": None, "n_violating_plants": None,
                        "note": "no prefilter given: tracking cannot be met without F"})
            continue
        v, j = r
        i = int(np.argmin(v))
        worst = float(v[i])
        ww = w[sel]
        out.append({"name": spec.name, "type": spec.kind, "passed": bool(worst >= -1e-9),
                    "worst_margin_db": worst, "worst_frequency_rad_s": float(ww[j[i]]),
                    "worst_plant": {"index": i, "parameters": {n: float(samples[n][i]) for n in names}},
                    "n_violating_plants": int(np.sum(v < -1e-9))})
    return out


def concat_spec_margins(parts: list) -> list:
    """Join the per-block results of :meth:`SpecGrid.margins` (a list per block) over plants."""
    out: list[str | tuple[np.ndarray, np.ndarray] | None] = []
    for rows in zip(*parts):
        if rows[0] is None or isinstance(rows[0], str):
            out.append(rows[0])
        else:
            out.append((np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows])))
    return out


def check_specs(specs, w, L, P, G, F, samples) -> list[dict]:
    """Margins (dB, positive = met) of every spec on grid ``w`` for responses (n_plants, n_w)."""
    grid = SpecGrid(specs, w, G, F)
    n = L.shape[0]
    parts = [grid.margins(L[sl], P[sl]) for sl in member_blocks(n, w.size)] or [grid.margins(L, P)]
    return _spec_summary(grid, w, concat_spec_margins(parts), samples)


STABILITY_METHODS = {
    "poles": "closed-loop poles (roots of den + num): exact for a rational loop, python-control's test",
    "nyquist+poles": "closed-loop poles and, as a cross-check, the Nyquist winding count: both must say stable",
    "nyquist": "Nyquist winding count (a continuous-time delay: the loop is not rational)",
}


def stability_method(L, nyquist_cross_check: bool = False) -> str:
    """How the stability of loop ``L`` is decided (:data:`STABILITY_METHODS`): a continuous loop
    with a delay by the Nyquist count; a rational loop (the sampled loop's integer delays are
    poles at z = 0) by its closed-loop poles, plus the Nyquist count with ``nyquist_cross_check``."""
    L = as_np(L)
    if L.dt is None and np.any(np.asarray(L.delay) != 0):
        return "nyquist"
    return "nyquist+poles" if nyquist_cross_check else "poles"


def stability_per_plant(L, w: np.ndarray, *, nyquist_cross_check: bool = False) -> dict:
    """Closed-loop stability of every member of the batched loop ``L`` (grid ``w`` sets the
    Nyquist contour's range): {"method", "stable" (bool array), "poles_stable" (None for the
    Nyquist-only method), "nyquist_unstable_count" (None when the count is not run)}."""
    L = as_np(L)
    method = stability_method(L, nyquist_cross_check)
    poles = None if method == "nyquist" else np.asarray(stable_by_poles(L), bool)
    nyq = nyquist_unstable_count(L, float(np.max(w)) * 10) if "nyquist" in method else None
    if poles is None:
        stable = nyq == 0
    elif nyq is None:
        stable = poles
    else:
        stable = poles & (nyq == 0)
    return {"method": method, "stable": np.asarray(stable, bool), "poles_stable": poles,
            "nyquist_unstable_count": nyq}


def _stability_summary(st: dict, mg: dict, samples, nyquist_cross_check: bool) -> dict:
    """The verifier's stability report from :func:`stability_per_plant` and :func:`margins`."""
    ok = st["stable"]
    res = {"method": st["method"], "nyquist_cross_check": bool(nyquist_cross_check)}
    if st["nyquist_unstable_count"] is not None:
        res["nyquist_inconclusive"] = int(np.sum(np.isnan(st["nyquist_unstable_count"])))
    if st["poles_stable"] is not None and st["nyquist_unstable_count"] is not None:
        res["n_pole_nyquist_disagreements"] = int(np.sum(st["poles_stable"] != (st["nyquist_unstable_count"] == 0)))
    res.update({
        "all_stable": bool(np.all(ok)),
        "n_unstable": int(np.sum(~ok)),
        "first_unstable_plant": ({"index": int(np.argmin(ok)),
                                  "parameters": {n: float(samples[n][int(np.argmin(ok))]) for n in samples}}
                                 if not np.all(ok) else None),
        "min_phase_margin_deg": float(np.min(mg["phase_margin_deg"])),
        "min_gain_margin_db": float(np.min(mg["gain_increase_margin_db"])),
        "max_gain_reduction_margin_db": float(np.max(mg["gain_reduction_margin_db"])),
        "gain_margin_note": "min_gain_margin_db: smallest gain increase to instability; "
                            "max_gain_reduction_margin_db: largest gain decrease to instability "
                            "(-inf: none, the loop is not conditionally stable)",
        "min_disk_margin_alpha": float(np.min(mg["disk_margin_alpha"])),
        "min_disk_gain_margin_db": float(np.min(mg["disk_gain_margin_db"])),
        "min_disk_phase_margin_deg": float(np.min(mg["disk_phase_margin_deg"])),
        "crossover_rad_s": [float(np.nanmin(mg["gain_crossover_rad_s"])), float(np.nanmax(mg["gain_crossover_rad_s"]))],
        "max_peak_T": float(np.max(mg["peak_T"])),
    })
    return res


def check_stability(L, w: np.ndarray, samples, *, nyquist_cross_check: bool = False) -> dict:
    """Closed-loop stability (:func:`stability_method`; ``method`` and ``nyquist_cross_check``
    recorded) and the gain, phase and disk margins of the batched loop ``L`` on grid ``w``."""
    L = as_np(L)
    return _stability_summary(stability_per_plant(L, w, nyquist_cross_check=nyquist_cross_check),
                              margins(L, w), samples, nyquist_cross_check)


def loop_per_plant(specs, w: np.ndarray, P, Gw: np.ndarray, Fw, L, *, nyquist_cross_check: bool = False) -> dict:
    """Every frequency-domain check of one loop, per plant: ``P`` the (batched) plant as seen by
    the loop (its delays included; evaluated on ``w``), ``Gw``/``Fw`` the controller's and
    prefilter's responses on ``w``, ``L`` the loop G·P as a batched TF (stability, margins).
    The plants x frequencies work runs in blocks of plants (each block's L(jω) = G·P computed
    once, used by every spec and the margins). Returns {"grid": SpecGrid, "specs": per spec
    (worst margin, index) arrays, "stability": :func:`stability_per_plant`, "margins":
    :func:`margins` arrays}."""
    P = as_np(P)
    L = as_np(L)
    n = int(np.prod(P.batch_shape)) if P.batch_shape else 1
    grid = SpecGrid(specs, w, Gw, Fw)
    x = grid_points(w, P.dt)
    V = powers_of(x, max(np.shape(P.num)[-1], np.shape(P.den)[-1]))
    parts = []
    mg = MarginAccumulator(L, w)
    if mg.n != n:
        raise QFTInputError("loop", f"{mg.n} loops for {n} plants", "one loop per plant")
    for sl in member_blocks(n, w.size):
        Pw = eval_on_grid(take_members(P, sl), x, V)
        Lw = Pw * Gw[None]
        parts.append(grid.margins(Lw, Pw))
        mg.add(sl, Lw)
    return {"grid": grid, "specs": concat_spec_margins(parts),
            "stability": stability_per_plant(L, w, nyquist_cross_check=nyquist_cross_check),
            "margins": {k: np.atleast_1d(v) for k, v in mg.result().items()}}


def check_step(t, y, y_upper, y_lower, samples) -> dict:
    """Step envelope: y_lower - tol <= y(t) <= y_upper + tol for every plant and time."""
    margin = np.minimum(y_upper[None] - y, y - y_lower[None])
    i, j = np.unravel_index(np.argmin(margin), margin.shape)
    worst = float(margin[i, j])
    return {"name": "step_envelope", "passed": bool(worst >= -STEP_TOL), "worst_margin": worst,
            "tolerance": STEP_TOL, "worst_time_s": float(t[j]),
            "worst_plant": {"index": int(i), "parameters": {n: float(samples[n][i]) for n in samples}},
            "n_violating_plants": int(np.sum(np.any(margin < -STEP_TOL, axis=1))),
            "max_overshoot": float(np.max(y) - 1.0),
            "final_value_range": [float(y[:, -1].min()), float(y[:, -1].max())]}


def verify(plant: UncertainPlant, controller: TransferFunction, prefilter: TransferFunction | None,
           specs: list[Spec], *, template_samples: dict, design_omegas, n_random: int = 1000,
           seed: int = 0, n_freq: int = 400, step_time_s: float | None = None, n_step: int = 1201,
           loop: SampledLoop | None = None, step_envelope: bool = True,
           nyquist_cross_check: bool = False) -> VerificationResult:
    """Verify ``controller`` (and ``prefilter``) on the template plants plus ``n_random`` fresh
    plants. ``step_envelope=False`` (``[verification] step_envelope``) skips the TU/TL step check.
    ``loop`` (the flown :class:`~qftjax.loop.SampledLoop`) adds the sampled-loop check
    (:func:`verify_sampled`); its result is ``.discrete`` (JSON ``"discrete"``).

    Stability (:func:`stability_method`, recorded as ``stability.method``): a rational loop (no
    plant delay; the sampled loop always) by its closed-loop poles, exact there; with
    ``nyquist_cross_check=True`` (``[verification] nyquist_cross_check``) also by the Nyquist
    winding count, both having to agree on stable; a continuous loop with a plant delay always
    by the Nyquist count."""
    if loop is not None and not isinstance(loop, SampledLoop):
        raise QFTInputError("loop", type(loop).__name__, "a qftjax.loop.SampledLoop (or None)")
    require_x64("verify")
    if n_random < 0:
        raise QFTInputError("verification.n_random", n_random, "an integer >= 0")
    samples = verification_samples(plant, template_samples, n_random, seed)
    P = plant_coeffs_np(plant, samples)
    controller_np = as_np(controller)
    prefilter_np = None if prefilter is None else as_np(prefilter)
    w = dense_grid(design_omegas, n_freq)
    Gw = freqresp_np(controller_np, w)
    Fw = None if prefilter_np is None else freqresp_np(prefilter_np, w)
    L = series(controller_np, P)
    pp = loop_per_plant(specs, w, P, Gw, Fw, L, nyquist_cross_check=nyquist_cross_check)
    spec_res = _spec_summary(pp["grid"], w, pp["specs"], samples)
    stab = _stability_summary(pp["stability"], pp["margins"], samples, nyquist_cross_check)
    tracking = [s for s in specs if s.kind == "tracking"]
    step = None
    if tracking and prefilter_np is not None and step_envelope:
        tr = tracking[0]
        assert tr.upper is not None and tr.lower is not None  # a tracking spec (Spec.__post_init__)
        if step_time_s is None:
            step_time_s = settle_horizon(tr.lower)
        t, yu = step_response(tr.upper, step_time_s, n_step)
        _, yl = step_response(tr.lower, step_time_s, n_step)
        if np.any(np.asarray(P.delay) != 0):
            dt = step_time_s / (n_step - 1) / 8
            # the continuous loop with a plant delay: stepped as a fine plain-Tustin/ZOH loop
            fine = SampledLoop(1.0 / dt, None, "derivative", 0, None)
            Gd, Pd, _ = sampled_loop_parts(controller_np, P, fine)
            _, Fd = sampled_controller(controller_np, fine, prefilter_np)
            _, yy, _ = loop_step_response(Fd, Gd, Pd, 8 * (n_step - 1) + 1)
            y = yy[:, ::8]
        else:
            _, y = step_response(series(prefilter_np, unity_feedback(L)), step_time_s, n_step)
        step = check_step(t, y, yu, yl, samples) if stab["all_stable"] else {
            "name": "step_envelope", "passed": False, "note": "skipped: closed loop unstable for some plant"}
    passed = all(r["passed"] for r in spec_res) and stab["all_stable"] and (step is None or step["passed"])
    res = VerificationResult(bool(passed), spec_res, stab, step, n_samples(samples), int(w.size),
                             (float(w.min()), float(w.max())))
    check_own_poles(res, controller_np, prefilter_np)
    if loop is not None:
        res.discrete = verify_sampled(plant, controller_np, prefilter_np, specs, samples, design_omegas, n_freq,
                                      step_time_s, loop, step_envelope, nyquist_cross_check=nyquist_cross_check)
    return res


def check_own_poles(res: VerificationResult, controller, prefilter) -> dict:
    """The controller's and prefilter's own poles (the frequency-domain checks see only |F| and
    the loop, not an unstable F): the prefilter must be stable (Re p < 0), the controller may have
    poles on the imaginary axis (integrators) but none in Re p > 0. Fails ``res`` otherwise and
    records the check in its JSON (``own_poles``)."""
    tol = 1e-9
    out: dict[str, Any] = {"name": "own_poles", "passed": True}
    for key, t, strict in (("controller", controller, False), ("prefilter", prefilter, True)):
        if t is None:
            continue
        p = np.asarray(roots(trim(np.asarray(t.den, float), np), np)).reshape(-1)
        bad = p[np.real(p) >= -tol] if strict else p[np.real(p) > tol * max(1.0, float(np.max(np.abs(p), initial=0.0)))]
        out[f"{key}_poles"] = [[float(z.real), float(z.imag)] for z in p]
        out[f"{key}_stable" if strict else f"{key}_no_rhp_poles"] = bool(bad.size == 0)
        if bad.size:
            out["passed"] = False
            out.setdefault("note", []).append(
                f"{key} has {bad.size} pole(s) at Re(s) {'>=' if strict else '>'} 0: "
                f"{[complex(round(z.real, 6), round(z.imag, 6)) for z in bad]}")
    res.extra["own_poles"] = out
    res.passed = bool(res.passed and out["passed"])
    return out


def verify_sampled(plant, controller, prefilter, specs, samples, design_omegas, n_freq, step_time_s,
                   loop: SampledLoop, step_envelope: bool = True, *,
                   nyquist_cross_check: bool = False) -> VerificationResult:
    """Checks of the flown, sampled loop L_d = G_d·P_zoh·z^-d on the grid up to Nyquist, exactly
    as ``loop`` describes it: rate, derivative filter and its mode, computation delay and prewarp.
    The prefilter is flown through the same (prewarped) Tustin map as the controller, as the
    flown attitude controller does."""
    rate = float(loop.rate_hz)
    nd = int(loop.computation_delay_samples)
    Gd, Pd, dly = sampled_loop_parts(controller, plant_coeffs_np(plant, samples), loop)
    nyq = np.pi * rate
    w = dense_grid(design_omegas, n_freq, w_max=0.999 * nyq)
    Gw = freqresp_np(Gd, w)
    Fd = None if prefilter is None else sampled_controller(controller, loop, prefilter)[1]
    Fw = None if Fd is None else freqresp_np(Fd, w)
    Pl = series(Pd, dly)
    pp = loop_per_plant(specs, w, Pl, Gw, Fw, rational_loop(Gd, Pl), nyquist_cross_check=nyquist_cross_check)
    spec_res = _spec_summary(pp["grid"], w, pp["specs"], samples)
    stab = _stability_summary(pp["stability"], pp["margins"], samples, nyquist_cross_check)
    step = None
    tracking = [s for s in specs if s.kind == "tracking"]
    if tracking and Fd is not None and step_envelope:
        tr = tracking[0]
        horizon = step_time_s or settle_horizon(tr.lower)
        n = int(round(horizon * rate)) + 1
        t, yu = step_response(tr.upper, (n - 1) / rate, n)
        _, yl = step_response(tr.lower, (n - 1) / rate, n)
        _, y, _ = loop_step_response(Fd, Gd, Pd, n, nd)
        step = check_step(t, y, yu, yl, samples) if stab["all_stable"] else {
            "name": "step_envelope", "passed": False, "note": "skipped: closed loop unstable for some plant"}
    passed = all(r["passed"] for r in spec_res) and stab["all_stable"] and (step is None or step["passed"])
    return VerificationResult(bool(passed), spec_res, stab, step, n_samples(samples), int(w.size),
                              (float(w.min()), float(w.max())), loop=f"sampled {rate:g} Hz",
                              extra=loop.to_json())
