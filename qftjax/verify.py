"""Classical verification of a QFT design over a dense frequency grid and every plant.

The verifier recomputes everything from the plant set, the controller G and the prefilter F: it
never looks at a tuner's loss. Checks: every spec on a dense log grid for every plant; closed-loop
stability (characteristic-polynomial roots and a Nyquist count, which also covers delays); gain,
phase and disk margins; step responses of F·L/(1+L) against the TU/TL step envelope; and the same
on the sampled loop (Tustin controller, ZOH plant, computation delay) when asked.

Everything after the plant coefficients is NumPy/SciPy (the sampled-loop parts are the NumPy
twins of :func:`qftjax.linear.realisation.sampled_loop_parts`, tested against it): a verifier built from
eager JAX operations paid one XLA compilation per operation and shape, seconds per call in a
fresh process. The plant coefficients come from one jitted evaluation of the plant's expressions
per batch-size bucket (:func:`plant_coeffs_np`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from qftjax import require_x64
from qftjax.errors import QFTInputError
from qftjax.linear.tf import TransferFunction
from qftjax.linear.margins import NpTF, as_np, margins, nyquist_unstable_count, polyadd, polymul, stable_by_poles
from qftjax.plants import UncertainPlant
from qftjax.specs import Spec
from qftjax.linear.timeresp import _trim_np, companion_np, expm_np, loop_step_response, step_response
from qftjax.uncertainty import concat_samples, n_samples


# ----------------------------------------------------------------------------- NumPy kernels
_PLANT_FNS: dict = {}


def _bucket(n: int) -> int:
    """Batch sizes are padded to 16, 32, 64, ... so one compiled plant evaluation serves many calls."""
    return max(16, 1 << int(np.ceil(np.log2(max(n, 1)))))


def plant_coeffs_np(plant: UncertainPlant, samples: dict) -> NpTF:
    """(num, den, delay) of ``plant`` for the ``samples`` as NumPy arrays, from one jitted
    evaluation of the plant per padded batch size (cached per plant object)."""
    import jax

    names = list(samples)
    n = n_samples(samples)
    nb = _bucket(n)
    key = (id(plant), tuple(names))
    if key not in _PLANT_FNS:
        def fn(p):
            t = plant.tf(p)
            import jax.numpy as jnp
            return t.num, t.den, jnp.broadcast_to(jnp.asarray(t.delay, float), t.num.shape[:-1])
        _PLANT_FNS[key] = (plant, jax.jit(fn))
    fn = _PLANT_FNS[key][1]
    padded = {k: np.concatenate([np.asarray(v, float), np.repeat(np.asarray(v, float)[:1], nb - n)]) for k, v in samples.items()}
    num, den, delay = (np.asarray(a)[:n] for a in fn(padded))
    return NpTF(_trim_np(num), _trim_np(den), delay, None)


def freqresp_np(sys, w, dt: float | None = None) -> np.ndarray:
    """Frequency response (batch + (F,)) of a (batched) TF at ``w`` rad/s, NumPy."""
    t = as_np(sys)
    w = np.asarray(w, float)
    dt = t.dt if dt is None else dt
    x = 1j * w if dt is None else np.exp(1j * w * dt)
    num, den = t.num[..., None, :], t.den[..., None, :]
    acc_n = np.zeros(np.broadcast_shapes(num.shape[:-1], x.shape), complex)
    acc_d = np.zeros(np.broadcast_shapes(den.shape[:-1], x.shape), complex)
    for k in range(num.shape[-1]):
        acc_n = acc_n * x + num[..., k]
    for k in range(den.shape[-1]):
        acc_d = acc_d * x + den[..., k]
    val = acc_n / acc_d
    d = np.asarray(t.delay, float)
    if np.any(d != 0):
        d = d[..., None]
        val = val * (np.exp(-x * d) if dt is None else np.exp(-np.log(x) * d / dt))
    return val


def _weight_db(spec: Spec, w) -> np.ndarray:
    """20·log10 |W(jω)| of a non-tracking spec (NumPy)."""
    v = spec.weight.value
    if isinstance(v, TransferFunction):
        return 20 * np.log10(np.abs(freqresp_np(v, w)))
    return np.full(np.shape(w), 20 * np.log10(float(v)))


def _bilinear_np(num, den, c):
    """s = c(z-1)/(z+1) into num/den (NumPy twin of the Tustin kernel in :mod:`qftjax.linear.tf`)."""
    num, den = np.asarray(num, float), np.asarray(den, float)
    n = max(num.shape[-1], den.shape[-1]) - 1
    num, den = polyadd(np.zeros(n + 1), num), polyadd(np.zeros(n + 1), den)
    basis = []
    for k in range(n + 1):
        p = np.array([1.0])
        for _ in range(n - k):
            p = np.convolve(p, [c, -c])
        for _ in range(k):
            p = np.convolve(p, [1.0, 1.0])
        basis.append(p)
    B = np.stack(basis)
    return num @ B, den @ B


def _charpoly_np(A):
    """det(zI - A), batched, Faddeev-LeVerrier (as :func:`qftjax.linear.tf.charpoly`)."""
    n = A.shape[-1]
    eye = np.eye(n)
    coeffs = [np.ones(A.shape[:-2])]
    M = np.zeros_like(A)
    for k in range(1, n + 1):
        M = A @ M + coeffs[-1][..., None, None] * eye
        coeffs.append(-np.trace(A @ M, axis1=-2, axis2=-1) / k)
    return np.stack(coeffs, axis=-1)


def zoh_np(num, den, dt: float):
    """ZOH equivalent (num, den in z, monic den) of batched proper continuous num/den."""
    num, den = _trim_np(num), _trim_np(den)
    n = den.shape[-1] - 1
    batch = np.broadcast_shapes(num.shape[:-1], den.shape[:-1])
    if n == 0:
        return np.broadcast_to(num / den, batch + (1,)), np.ones(batch + (1,))
    num = np.concatenate([np.zeros(num.shape[:-1] + (n + 1 - num.shape[-1],)), num], -1)
    num = np.broadcast_to(num, batch + (n + 1,)).reshape(-1, n + 1)
    den = np.broadcast_to(den, batch + (n + 1,)).reshape(-1, n + 1)
    num, den = num / den[:, :1], den / den[:, :1]
    A, Bv, C, D = companion_np(num, den)
    M = np.zeros((A.shape[0], n + 1, n + 1))
    M[:, :n, :n] = A * dt
    M[:, :n, n] = Bv * dt
    E = expm_np(M)
    Ad, Bd = E[:, :n, :n], E[:, :n, n:]
    dz = _charpoly_np(Ad)
    nz = _charpoly_np(Ad - Bd @ C[:, None, :]) - dz + D[:, None] * dz
    return nz.reshape(batch + (n + 1,)), dz.reshape(batch + (n + 1,))


def with_derivative_filter_np(G, cutoff_hz: float | None) -> NpTF:
    """NumPy twin of :func:`qftjax.linear.realisation.with_derivative_filter`."""
    g = as_np(G)
    if cutoff_hz is None:
        return NpTF(_trim_np(g.num), _trim_np(g.den), g.delay, None)
    if not (cutoff_hz > 0 and np.isfinite(cutoff_hz)):
        raise QFTInputError("discrete.derivative_filter_hz", cutoff_hz, "a cutoff > 0 Hz (or omit it)")
    if g.num.ndim > 1 or g.den.ndim > 1:
        raise QFTInputError("controller", "batched", "realise one controller at a time")
    den = _trim_np(g.den)
    q, num = np.polydiv(_trim_np(g.num), den)   # G = q(s) + num/den (as split_polynomial_part)
    num = num if num.size else np.zeros(1)
    wf = 2 * np.pi * cutoff_hz
    deg = q.size - 1
    for i, c in enumerate(q):
        k = deg - i
        if c == 0:
            continue
        if k == 0:
            tn, td = np.array([float(c)]), np.array([1.0])
        else:
            tn = np.zeros(k + 1)
            tn[0] = c
            td = np.array([1.0])
            for _ in range(k):
                td = np.convolve(td, [1.0 / wf, 1.0])
        num, den = polyadd(polymul(num, td), polymul(tn, den)), polymul(den, td)
    return NpTF(num, den, g.delay, None)


def sampled_loop_parts_np(G, P, rate_hz: float, derivative_filter_hz: float | None = None,
                          prewarp_rad_s: float | None = None, computation_delay_samples: int = 1):
    """NumPy twin of :func:`qftjax.linear.realisation.sampled_loop_parts`: (G_d, P_d, z^-d) as
    :class:`~qftjax.linear.margins.NpTF` (discrete, sample time 1/rate)."""
    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise QFTInputError("discrete.rate_hz", rate_hz, "a sample rate > 0 Hz")
    if computation_delay_samples < 0:
        raise QFTInputError("discrete.computation_delay_samples", computation_delay_samples, "an integer >= 0")
    dt = 1.0 / rate_hz
    Gf = with_derivative_filter_np(G, derivative_filter_hz)
    c = 2.0 / dt if prewarp_rad_s is None else prewarp_rad_s / np.tan(prewarp_rad_s * dt / 2.0)
    gn, gd = _bilinear_np(Gf.num, Gf.den, c)
    gn, gd = gn / gd[..., :1], gd / gd[..., :1]
    p = as_np(P)
    pn, pd = zoh_np(p.num, p.den, dt)
    plant_delay = np.round(np.asarray(p.delay, float) / dt) * dt
    return (NpTF(gn, gd, np.asarray(Gf.delay, float), dt), NpTF(pn, pd, plant_delay, dt),
            NpTF(np.array([1.0]), np.array([1.0]), np.asarray(computation_delay_samples * dt), dt))


def _series(a: NpTF, b: NpTF) -> NpTF:
    return NpTF(polymul(a.num, b.num), polymul(a.den, b.den), np.asarray(a.delay) + np.asarray(b.delay), a.dt)


def _closed(a: NpTF) -> NpTF:
    """a/(1+a) (rational, no delay)."""
    return NpTF(a.num, polyadd(a.den, a.num), np.zeros(np.shape(a.delay)), a.dt)

STEP_TOL = 1e-3  # envelope tolerance, fraction of the final value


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
    fresh = plant.box.sample(n_random, "uniform", seed=seed + 7919)
    return concat_samples(template_samples, fresh)


def _spec_values(spec: Spec, L, P, G, F):
    S = 1.0 / (1.0 + L)
    if spec.kind == "stability":
        return np.abs(L * S)
    if spec.kind == "output_disturbance":
        return np.abs(S)
    if spec.kind == "input_disturbance":
        return np.abs(P * S)
    if spec.kind == "control_effort":
        return np.abs(G * S)
    raise AssertionError(spec.kind)


def check_specs(specs, w, L, P, G, F, samples) -> list[dict]:
    """Margins (dB, positive = met) of every spec on grid ``w`` for responses (n_plants, n_w)."""
    out = []
    names = list(samples)
    for spec in specs:
        m = spec.applies(w)
        if not np.any(m):
            out.append({"name": spec.name, "type": spec.kind, "passed": True, "worst_margin_db": None,
                        "worst_frequency_rad_s": None, "worst_plant": None, "n_violating_plants": 0,
                        "note": "no checked frequency inside the spec's range"})
            continue
        ww = w[m]
        if spec.kind == "tracking":
            if F is None:
                out.append({"name": spec.name, "type": spec.kind, "passed": False, "worst_margin_db": None,
                            "worst_frequency_rad_s": None, "worst_plant": None, "n_violating_plants": None,
                            "note": "no prefilter given: tracking cannot be met without F"})
                continue
            FT = np.abs(F[None, m] * (L[:, m] / (1.0 + L[:, m])))
            up = np.abs(freqresp_np(spec.upper, ww))
            lo = np.abs(freqresp_np(spec.lower, ww))
            margin = np.minimum(20 * np.log10(up)[None] - 20 * np.log10(FT), 20 * np.log10(FT) - 20 * np.log10(lo)[None])
        else:
            val = _spec_values(spec, L[:, m], P[:, m], G[None, m], F)
            margin = _weight_db(spec, ww)[None] - 20 * np.log10(val)
        margin = np.where(np.isfinite(margin), margin, -np.inf)
        i, j = np.unravel_index(np.argmin(margin), margin.shape)
        worst = float(margin[i, j])
        out.append({"name": spec.name, "type": spec.kind, "passed": bool(worst >= -1e-9),
                    "worst_margin_db": worst, "worst_frequency_rad_s": float(ww[j]),
                    "worst_plant": {"index": int(i), "parameters": {n: float(samples[n][i]) for n in names}},
                    "n_violating_plants": int(np.sum(np.any(margin < -1e-9, axis=1)))})
    return out


def _rational_loop(G, P) -> NpTF:
    """L = G·P as a batched rational TF; delays kept in ``delay`` (continuous) or turned into
    poles at the origin (discrete, integer samples)."""
    L = _series(as_np(G), as_np(P))
    if L.dt is not None:
        d = np.round(np.asarray(L.delay) / L.dt).astype(int)
        if np.any(d > 0):
            dmax = int(d.max())
            if np.any(d != dmax):
                raise QFTInputError("plant.delay", "varies across plants", "discrete check needs one delay in samples")
            zpow = np.zeros(dmax + 1)
            zpow[0] = 1.0
            L = NpTF(L.num, polymul(L.den, zpow), np.zeros(np.shape(L.delay)), L.dt)
    return L


def check_stability(L, w: np.ndarray, samples) -> dict:
    L = as_np(L)
    has_delay = L.dt is None and np.any(np.asarray(L.delay) != 0)
    n_unstable = nyquist_unstable_count(L, float(w.max()) * 10)
    ok_nyq = n_unstable == 0
    res = {"method": "nyquist" + ("" if has_delay else "+poles"),
           "nyquist_inconclusive": int(np.sum(np.isnan(n_unstable)))}
    if not has_delay:
        ok_poles = stable_by_poles(L)
        res["n_pole_nyquist_disagreements"] = int(np.sum(ok_poles != ok_nyq))
        ok = ok_poles & ok_nyq
    else:
        ok = ok_nyq
    mg = margins(L, w)
    res.update({
        "all_stable": bool(np.all(ok)),
        "n_unstable": int(np.sum(~ok)),
        "first_unstable_plant": ({"index": int(np.argmin(ok)), "parameters": {n: float(samples[n][int(np.argmin(ok))]) for n in samples}}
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


def check_step(t, y, y_upper, y_lower, samples) -> dict:
    """Step envelope: y_lower - tol <= y(t) <= y_upper + tol for every plant and time."""
    margin = np.minimum(y_upper[None] - y, y - y_lower[None])
    i, j = np.unravel_index(np.argmin(margin), margin.shape)
    worst = float(margin[i, j])
    return {"name": "step_envelope", "passed": bool(worst >= -STEP_TOL), "worst_margin": worst,
            "tolerance": STEP_TOL, "worst_time_s": float(t[j]),
            "worst_plant": {"index": int(i), "parameters": {n: float(samples[n][i]) for n in samples}},
            "n_violating_plants": int(np.sum(np.any(margin < -STEP_TOL, axis=1))),
            "max_overshoot": float(np.max(y) - 1.0), "final_value_range": [float(y[:, -1].min()), float(y[:, -1].max())]}


def verify(plant: UncertainPlant, controller: TransferFunction, prefilter: TransferFunction | None,
           specs: list[Spec], *, template_samples: dict, design_omegas, n_random: int = 1000,
           seed: int = 0, n_freq: int = 400, step_time_s: float | None = None, n_step: int = 1201,
           discrete: dict | None = None) -> VerificationResult:
    """Verify ``controller`` (and ``prefilter``) on the template plants plus ``n_random`` fresh
    plants. ``discrete = {"rate_hz": 400, "derivative_filter_hz": 20, "computation_delay_samples": 1}``
    adds the sampled-loop check."""
    require_x64("verify")
    if n_random < 0:
        raise QFTInputError("verification.n_random", n_random, "an integer >= 0")
    samples = verification_samples(plant, template_samples, n_random, seed)
    P = plant_coeffs_np(plant, samples)
    controller = as_np(controller)
    prefilter = None if prefilter is None else as_np(prefilter)
    w = dense_grid(design_omegas, n_freq)
    Pw = freqresp_np(P, w)
    Gw = freqresp_np(controller, w)
    Fw = None if prefilter is None else freqresp_np(prefilter, w)
    Lw = Gw[None] * Pw
    spec_res = check_specs(specs, w, Lw, Pw, Gw, Fw, samples)
    L = _series(controller, P)
    stab = check_stability(L, w, samples)
    tracking = [s for s in specs if s.kind == "tracking"]
    step = None
    if tracking and prefilter is not None:
        tr = tracking[0]
        if step_time_s is None:
            step_time_s = _settle_horizon(tr.lower)
        t, yu = step_response(tr.upper, step_time_s, n_step)
        _, yl = step_response(tr.lower, step_time_s, n_step)
        if np.any(np.asarray(P.delay) != 0):
            dt = step_time_s / (n_step - 1) / 8
            Gd, Pd, _ = sampled_loop_parts_np(controller, P, 1.0 / dt, None, None, 0)
            fn, fd = _bilinear_np(prefilter.num, prefilter.den, 2.0 / dt)
            _, yy, _ = loop_step_response(NpTF(fn / fd[..., :1], fd / fd[..., :1], np.asarray(prefilter.delay), dt),
                                          Gd, Pd, 8 * (n_step - 1) + 1)
            y = yy[:, ::8]
        else:
            _, y = step_response(_series(prefilter, _closed(L)), step_time_s, n_step)
        step = check_step(t, y, yu, yl, samples) if stab["all_stable"] else {
            "name": "step_envelope", "passed": False, "note": "skipped: closed loop unstable for some plant"}
    passed = all(r["passed"] for r in spec_res) and stab["all_stable"] and (step is None or step["passed"])
    res = VerificationResult(bool(passed), spec_res, stab, step, n_samples(samples), int(w.size),
                             (float(w.min()), float(w.max())))
    if discrete is not None:
        res.discrete = verify_sampled(plant, controller, prefilter, specs, samples, design_omegas, n_freq,
                                      step_time_s, discrete)
    return res


def verify_sampled(plant, controller, prefilter, specs, samples, design_omegas, n_freq, step_time_s,
                   discrete: dict) -> VerificationResult:
    """Checks of the flown, sampled loop L_d = G_d·P_zoh·z^-d on the grid up to Nyquist."""
    unknown = set(discrete) - {"rate_hz", "derivative_filter_hz", "computation_delay_samples", "prewarp_rad_s"}
    if unknown:
        raise QFTInputError("discrete", sorted(unknown), "allowed: rate_hz, derivative_filter_hz, "
                            "computation_delay_samples, prewarp_rad_s")
    rate = float(discrete.get("rate_hz", 400.0))
    nd = int(discrete.get("computation_delay_samples", 1))
    Gd, Pd, dly = sampled_loop_parts_np(controller, plant_coeffs_np(plant, samples), rate,
                                        discrete.get("derivative_filter_hz"), discrete.get("prewarp_rad_s"), nd)
    nyq = np.pi * rate
    w = dense_grid(design_omegas, n_freq, w_max=0.999 * nyq)
    Pw = freqresp_np(_series(Pd, dly), w)
    Gw = freqresp_np(Gd, w)
    Fd = None
    if prefilter is not None:
        pf = as_np(prefilter)
        fn, fd = _bilinear_np(pf.num, pf.den, 2.0 * rate)
        Fd = NpTF(fn / fd[..., :1], fd / fd[..., :1], np.asarray(pf.delay, float), 1.0 / rate)
    Fw = None if Fd is None else freqresp_np(Fd, w)
    Lw = Gw[None] * Pw
    spec_res = check_specs(specs, w, Lw, Pw, Gw, Fw, samples)
    L = _rational_loop(Gd, _series(Pd, dly))
    stab = check_stability(L, w, samples)
    step = None
    tracking = [s for s in specs if s.kind == "tracking"]
    if tracking and Fd is not None:
        tr = tracking[0]
        horizon = step_time_s or _settle_horizon(tr.lower)
        n = int(round(horizon * rate)) + 1
        t, yu = step_response(tr.upper, (n - 1) / rate, n)
        _, yl = step_response(tr.lower, (n - 1) / rate, n)
        _, y, _ = loop_step_response(Fd, Gd, Pd, n, nd)
        step = check_step(t, y, yu, yl, samples) if stab["all_stable"] else {
            "name": "step_envelope", "passed": False, "note": "skipped: closed loop unstable for some plant"}
    passed = all(r["passed"] for r in spec_res) and stab["all_stable"] and (step is None or step["passed"])
    return VerificationResult(bool(passed), spec_res, stab, step, n_samples(samples), int(w.size),
                              (float(w.min()), float(w.max())), loop=f"sampled {rate:g} Hz",
                              extra={"rate_hz": rate, "derivative_filter_hz": discrete.get("derivative_filter_hz"),
                                     "computation_delay_samples": nd})


def _settle_horizon(T) -> float:
    """About five times the slowest time constant of T (s)."""
    from qftjax.linear.margins import roots
    p = roots(np.asarray(T.den, float))
    slow = np.min(np.abs(p.real[p.real < 0])) if np.any(p.real < 0) else 1.0
    return float(5.0 / slow)
