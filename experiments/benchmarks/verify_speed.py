"""Classical verification of one design (the shipped paper problem, hand design) on 10^4 plants x
1500 frequencies, :func:`qftjax.verify.verify` (every spec, closed-loop stability, gain/phase/disk
margins; the continuous loop and the flown 400 Hz loop: Tustin controller with its derivative
filter, ZOH plant, computation delay) against a per-plant python-control loop doing the same
checks, timed in the same run.

The python-control loop is timed on a subset of the plants (two subset sizes, to show the
per-plant time is steady) and EXTRAPOLATED linearly to the full plant count
(``extrapolated_from_n_plants``). On that subset its per-plant, per-spec worst margins (dB),
stability verdicts and gain/phase margins are compared with qftjax's
(:func:`qftjax.plant_verdicts.plant_verdicts`, the same checks as ``verify`` per plant, and
``verify`` itself run on the subset): the speed ratio counts only when they agree.

Two qftjax configurations are timed and checked (``configurations`` in the JSON): the default
(``[verification] nyquist_cross_check = false``: the loops here are rational, so stability is
decided by the closed-loop poles, as python-control does) and ``nyquist_cross_check = true``
(poles and, as a cross-check, a 6000-point Nyquist winding count per plant and loop). Each has
its warm time (best of a few calls in this process), its cold time (the first ``verify`` call in
a fresh Python process, the jitted plant evaluation compiled there), its speed-up over the
python-control loop and its own accuracy check; the top-level ``speedup_warm``/``met``/
``accuracy`` are the default configuration's.

The step envelope (a time-domain check, ``[verification] step_envelope``) is left out of the
timed comparison on both sides (``step_envelope=False``); qftjax's time with it is reported.
"""
from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

NAME = "verify_speed"

TARGET_SPEEDUP = 50.0
MARGIN_TOL_DB = 0.05      # per-plant, per-spec worst margin agreement (dB)
PM_TOL_DEG = 0.01         # phase margin agreement (deg)
GM_TOL_DB = 0.01          # gain margin agreement (dB)
STABLE_TOL = 1e-9         # pole tolerance, as qftjax.linear.margins.stable_by_poles

# The paper plant set, written out for the reference (checked against the config's plant):
# P(s) = 1 / (iyy s^2 (tau_m s + 1)) = 1 / (iyy tau_m s^3 + iyy s^2)
PAPER_PLANT = "num=['1'], den=['iyy*tau_m', 'iyy', '0', '0'], delay=0.0"


def sizes(quick: bool) -> dict:
    if quick:
        return {"n_plants": 500, "n_freq": 300, "n_ref": 20}
    return {"n_plants": 10_000, "n_freq": 1500, "n_ref": 200}


def problem(n_plants: int):
    """(cfg, template_samples, n_random, seed): the shipped paper problem with ``n_plants`` plants
    (the template grid plus fresh uniform draws, as the verifier draws them)."""
    from sims.study import load_study
    cfg = load_study("paper").problem
    if cfg.plant.description != PAPER_PLANT:
        raise RuntimeError(f"the reference hard-codes the paper plant {PAPER_PLANT!r}; "
                           f"config has {cfg.plant.description!r}")
    ts = cfg.template_samples()
    n_t = len(next(iter(ts.values())))
    if n_plants < n_t:
        raise ValueError(f"n_plants must be >= the {n_t} template plants")
    return cfg, ts, n_plants - n_t, int(cfg.verification.seed)


# qftjax configurations timed: name -> [verification] nyquist_cross_check
CONFIGURATIONS = {"default_poles": False, "nyquist_cross_check": True}


def run_ours(cfg, ts, n_random, seed, n_freq, step_envelope=False, nyquist_cross_check=False):
    from qftjax.verify import verify
    return verify(cfg.plant, cfg.controller, cfg.prefilter, list(cfg.specs), template_samples=ts,
                  design_omegas=cfg.frequencies_rad_s, n_random=n_random, seed=seed, n_freq=n_freq,
                  loop=cfg.loop, step_envelope=step_envelope, nyquist_cross_check=nyquist_cross_check)


def cold_time(n_plants: int, n_freq: int, nyquist_cross_check: bool, timeout_s: float = 900.0) -> dict:
    """The first ``verify`` call in a fresh Python process (the config loaded first, untimed):
    {"cold_s", "how"}; on a failure of the subprocess, {"cold_s": None, "error"}."""
    code = ("import time, qftjax; qftjax.enable_x64(); "
            "from experiments.benchmarks.verify_speed import problem, run_ours; "
            f"cfg, ts, nr, seed = problem({int(n_plants)}); t0 = time.perf_counter(); "
            f"run_ours(cfg, ts, nr, seed, {int(n_freq)}, nyquist_cross_check={bool(nyquist_cross_check)}); "
            "print(repr(time.perf_counter() - t0))")
    root = Path(__file__).resolve().parents[2]
    try:
        p = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=False,
                           timeout=timeout_s, env={**os.environ, "PYTHONPATH": os.pathsep.join(
                               [str(root)] + [x for x in os.environ.get("PYTHONPATH", "").split(os.pathsep) if x])})
        if p.returncode != 0:
            return {"cold_s": None, "error": p.stderr[-2000:]}
        return {"cold_s": float(p.stdout.strip().splitlines()[-1]),
                "how": "first verify call in a fresh python process (config loaded first, untimed)"}
    except (subprocess.SubprocessError, OSError, ValueError, IndexError) as e:
        return {"cold_s": None, "error": repr(e)}


# ------------------------------------------------------------------ python-control reference
def _filtered_controller(ct, num, den, loop):
    """The controller as flown (the [loop] derivative filter), built from python-control pieces:
    'derivative' mode: C = r/den + sum_i q_i (s F)^i with F = w_f/(s + w_f) and num/den = q + r/den;
    'error' mode: C = (num/den) F^m (m = deg num - deg den)."""
    num, den = np.trim_zeros(np.asarray(num, float), "f"), np.trim_zeros(np.asarray(den, float), "f")
    m = num.size - den.size
    C = ct.tf(num, den)
    if m <= 0 or loop.derivative_filter_hz is None:
        return C
    wf = 2 * np.pi * loop.derivative_filter_hz
    F = ct.tf([wf], [1.0, wf])
    if loop.filter_mode == "error":
        return C * F ** m
    q, r = np.polydiv(num, den)
    out = ct.tf(r, den)
    sF = ct.tf([wf, 0.0], [1.0, wf])
    for i, qi in enumerate(q[::-1]):        # q_i s^i -> q_i (s F)^i
        out = out + (qi * sF ** i if i else ct.tf([qi], [1.0]))
    return out


def _spec_margins(specs, w, mags, weights_db):
    """Worst margin (dB) per spec from the closed-loop magnitudes ``mags`` (kind -> |.| on w)."""
    out = {}
    for s in specs:
        m = weights_db[s.name]["mask"]
        if not np.any(m):
            out[s.name] = np.inf
            continue
        if s.kind == "tracking":
            ft = 20 * np.log10(mags["tracking"][m])
            mg = np.minimum(weights_db[s.name]["upper"] - ft, ft - weights_db[s.name]["lower"])
        else:
            mg = weights_db[s.name]["w"] - 20 * np.log10(mags[s.kind][m])
        out[s.name] = float(np.min(np.where(np.isfinite(mg), mg, -np.inf)))
    return out


def _weights(ct, specs, w, x):
    """|W|, |TU|, |TL| in dB at the points x (jw or e^{jw dt}) of the spec masks (plant-independent,
    computed once per loop as the verifier does)."""
    def db(t, xx):
        return 20 * np.log10(np.abs(ct.tf(np.asarray(t.num, float), np.asarray(t.den, float))(xx)))
    out = {}
    for s in specs:
        lo, hi = s.freq_range_rad_s
        m = (w >= lo) & (w <= hi)
        d = {"mask": m}
        if s.kind == "tracking":
            # the bounds are continuous models, evaluated at jw in both loops (as the verifier does)
            d.update(upper=db(s.upper, 1j * w[m]), lower=db(s.lower, 1j * w[m]))
        else:
            v = s.weight.value
            d["w"] = db(v, 1j * w[m]) if hasattr(v, "num") else np.full(int(m.sum()), 20 * np.log10(float(v)))
        out[s.name] = d
    return out


_PC_TIMES: dict = {}


def _reset_times():
    _PC_TIMES.clear()
    _PC_TIMES.update(stability_margins_continuous=0.0, stability_margins_sampled=0.0, sample_system_zoh=0.0)


_reset_times()


def _loop_checks(ct, L, P, C, F, specs, w, x, weights, discrete):
    """Every check of one loop of one plant, with python-control."""
    T = ct.feedback(L, 1)
    need = {s.kind for s in specs}
    mags = {}
    mags["stability"] = np.abs(T(x))
    if "output_disturbance" in need:
        mags["output_disturbance"] = np.abs(ct.feedback(1, L)(x))
    if "input_disturbance" in need:
        mags["input_disturbance"] = np.abs(ct.feedback(P, C)(x))
    if "control_effort" in need:
        mags["control_effort"] = np.abs(ct.feedback(C, P)(x))
    if "tracking" in need and F is not None:
        mags["tracking"] = np.abs((F * T)(x))
    margins = _spec_margins(specs, w, mags, weights)
    p = ct.poles(T)
    stable = bool(np.all(np.abs(p) < 1 - STABLE_TOL)) if discrete else bool(np.all(p.real < -STABLE_TOL))
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        # discrete loops: "Falling back to 'frd' method" (crossings still refined on the exact response)
        warnings.simplefilter("ignore", UserWarning)
        gm, pm, _sm, _w180, _wc, _ws = ct.stability_margins(L, returnall=True)
    _PC_TIMES["stability_margins_" + ("sampled" if discrete else "continuous")] += time.perf_counter() - t0
    gm, pm = np.asarray(gm, float), np.asarray(pm, float)
    up = gm[gm > 1.0]
    gm_inc_db = float(20 * np.log10(up.min())) if up.size else np.inf
    pm_deg = float(pm[np.argmin(np.abs(pm))]) if pm.size else np.inf
    passed = stable and all(v >= -1e-9 for v in margins.values())
    return {"margins_db": margins, "stable": stable, "phase_margin_deg": pm_deg, "gain_margin_db": gm_inc_db,
            "passed": passed}


class PythonControlVerifier:
    """Per-plant verification of the paper problem with python-control (plant-independent parts,
    the controller's and prefilter's realisations and the spec weights, built once)."""

    def __init__(self, cfg, n_freq):
        from qftjax.optional import import_optional
        ct = import_optional("control", "the verify_speed benchmark's python-control baseline")

        from qftjax.verify import dense_grid
        self.ct = ct
        self.specs = list(cfg.specs)
        loop = cfg.loop
        self.loop = loop
        self.dt = loop.dt
        G, Fp = cfg.controller, cfg.prefilter
        self.C = ct.tf(np.asarray(G.num, float), np.asarray(G.den, float))
        self.F = None if Fp is None else ct.tf(np.asarray(Fp.num, float), np.asarray(Fp.den, float))
        self.w = dense_grid(cfg.frequencies_rad_s, n_freq)
        self.wd = dense_grid(cfg.frequencies_rad_s, n_freq, w_max=0.999 * loop.nyquist_rad_s)
        self.x, self.xd = 1j * self.w, np.exp(1j * self.wd * self.dt)
        self.weights = _weights(ct, self.specs, self.w, self.x)
        self.weights_d = _weights(ct, self.specs, self.wd, self.xd)
        Cf = _filtered_controller(ct, G.num, G.den, loop)
        self.Cd = ct.sample_system(Cf, self.dt, "tustin", prewarp_frequency=loop.prewarp_rad_s)
        self.Fd = None if self.F is None else ct.sample_system(self.F, self.dt, "tustin",
                                                               prewarp_frequency=loop.prewarp_rad_s)
        nd = int(loop.computation_delay_samples)
        self.zdel = ct.tf([1.0], [1.0] + [0.0] * nd, self.dt)

    def plant(self, iyy, tau_m):
        ct = self.ct
        P = ct.tf([1.0], [iyy * tau_m, iyy, 0.0, 0.0])
        cont = _loop_checks(ct, self.C * P, P, self.C, self.F, self.specs, self.w, self.x, self.weights, False)
        t0 = time.perf_counter()
        Pd = ct.sample_system(P, self.dt, "zoh") * self.zdel     # paper plant: no delay of its own
        _PC_TIMES["sample_system_zoh"] += time.perf_counter() - t0
        samp = _loop_checks(ct, self.Cd * Pd, Pd, self.Cd, self.Fd, self.specs, self.wd, self.xd,
                            self.weights_d, True)
        return {"continuous": cont, "sampled": samp}

    def run(self, samples):
        n = len(samples["iyy"])
        return [self.plant(float(samples["iyy"][i]), float(samples["tau_m"][i])) for i in range(n)]


# ----------------------------------------------------------------------------- comparison
def qftjax_stability_parts(cfg, samples, n_freq) -> dict:
    """qftjax's two stability tests per plant, separately (``plant_verdicts``' ``stable`` is the
    poles by default, both with the cross-check): {loop: {"poles": bool array, "nyquist_count":
    float array}}."""
    from qftjax.linear.margins import as_np, nyquist_unstable_count, stable_by_poles
    from qftjax.linear.realisation import sampled_loop_parts
    from qftjax.linear.freqresp import rational_loop, series
    from qftjax.verify import dense_grid, plant_coeffs_np
    P = plant_coeffs_np(cfg.plant, samples)
    G = as_np(cfg.controller)
    w = dense_grid(cfg.frequencies_rad_s, n_freq)
    wd = dense_grid(cfg.frequencies_rad_s, n_freq, w_max=0.999 * cfg.loop.nyquist_rad_s)
    Gd, Pd, dly = sampled_loop_parts(G, P, cfg.loop)
    out = {}
    for key, L, ww in (("continuous", series(G, P), w), ("sampled", rational_loop(Gd, series(Pd, dly)), wd)):
        out[key] = {"poles": np.asarray(stable_by_poles(L), bool),
                    "nyquist_count": np.asarray(nyquist_unstable_count(L, float(ww.max()) * 10), float)}
    return out


def compare(ref, ours_pv, subset_verify=None, ref_verify=None, parts=None, samples=None) -> dict:
    """Per-plant agreement of the python-control results ``ref`` (list of per-plant dicts) with
    qftjax's ``plant_verdicts`` output on the same plants; plus ``verify`` on those plants
    against the reference's worst plant."""
    out = {}
    all_ok = True
    for key in ("continuous", "sampled"):
        q = ours_pv[key]
        d = {"spec_max_abs_diff_db": {}}
        for name, arr in q["margins_db"].items():
            r = np.array([p[key]["margins_db"][name] for p in ref])
            d["spec_max_abs_diff_db"][name] = float(np.max(np.abs(r - np.asarray(arr))))
        d["max_abs_margin_diff_db"] = max(d["spec_max_abs_diff_db"].values())
        rs = np.array([p[key]["stable"] for p in ref])
        rp = np.array([p[key]["passed"] for p in ref])
        d["stability_verdicts_agree"] = bool(np.array_equal(rs, np.asarray(q["stable"], bool)))
        d["pass_verdicts_agree"] = bool(np.array_equal(rp, np.asarray(q["passed"], bool)))
        d["n_stable"] = int(rs.sum())
        d["n_stable_qftjax"] = int(np.sum(q["stable"]))
        if parts is not None:
            pp = parts[key]
            d["pole_verdicts_agree"] = bool(np.array_equal(rs, pp["poles"]))
            bad = np.nonzero(rs != np.asarray(q["stable"], bool))[0]
            d["disagreeing_plants"] = [
                {"subset_index": int(i), "parameters": {k: float(v[i]) for k, v in (samples or {}).items()},
                 "python_control_poles_stable": bool(rs[i]), "qftjax_poles_stable": bool(pp["poles"][i]),
                 "qftjax_nyquist_unstable_count": float(pp["nyquist_count"][i])} for i in bad]
        d["n_passed"] = int(rp.sum())

        def diff(field, key=key, q=q):
            a = np.array([p[key][field] for p in ref], float)
            b = np.asarray(q[field], float)
            both_inf = np.isinf(a) & np.isinf(b) & (np.sign(a) == np.sign(b))
            with np.errstate(invalid="ignore"):
                return float(np.max(np.where(both_inf, 0.0, np.abs(a - b))))
        d["phase_margin_max_abs_diff_deg"] = diff("phase_margin_deg")
        d["gain_margin_max_abs_diff_db"] = diff("gain_margin_db")
        ok = (d["max_abs_margin_diff_db"] <= MARGIN_TOL_DB and d["stability_verdicts_agree"]
              and d["pass_verdicts_agree"] and d["phase_margin_max_abs_diff_deg"] <= PM_TOL_DEG
              and d["gain_margin_max_abs_diff_db"] <= GM_TOL_DB)
        d["agree"] = bool(ok)
        all_ok &= ok
        out[key] = d
    if subset_verify is not None:
        ref = ref if ref_verify is None else ref_verify
        worst = {}
        for key, v in (("continuous", subset_verify), ("sampled", subset_verify.discrete)):
            for s in v.specs:
                r = min(p[key]["margins_db"][s["name"]] for p in ref)
                worst[f"{key}/{s['name']}"] = abs(r - s["worst_margin_db"])
            n_unst = sum(not p[key]["stable"] for p in ref)
            if n_unst != v.stability["n_unstable"]:
                all_ok = False
            pm_ref = min(p[key]["phase_margin_deg"] for p in ref)
            worst[f"{key}/min_phase_margin_deg"] = abs(pm_ref - v.stability["min_phase_margin_deg"])
        out["verify_on_subset_worst_abs_diff"] = worst
        m = max(v for k, v in worst.items() if not k.endswith("_deg"))
        out["verify_on_subset_max_abs_diff_db"] = m
        all_ok &= m <= MARGIN_TOL_DB
    out["stability_note"] = ("qftjax's per-plant stability verdict is the closed-loop poles (default: the loops "
                             "here are rational) or the poles AND a Nyquist count (nyquist_cross_check); the "
                             "python-control reference uses the closed-loop poles only. pole_verdicts_agree "
                             "compares the pole tests alone; disagreeing_plants lists any plant where the verdicts "
                             "differ, with qftjax's separate pole verdict and Nyquist count")
    out["tolerances"] = {"margin_db": MARGIN_TOL_DB, "phase_margin_deg": PM_TOL_DEG, "gain_margin_db": GM_TOL_DB}
    out["agree"] = bool(all_ok)
    return out


def _subset(samples: dict, n: int) -> dict:
    """``n`` plants evenly spread over the full plant set (template plants and random draws)."""
    N = len(next(iter(samples.values())))
    idx = np.unique(np.linspace(0, N - 1, n).round().astype(int))
    return {k: np.asarray(v)[idx] for k, v in samples.items()}


def _machine() -> dict:
    import jax
    info = {"python": platform.python_version(), "system": platform.platform(), "processor": platform.machine(),
            "cpu_count": os.cpu_count(), "jax_backend": jax.default_backend()}
    try:
        info["loadavg_1_5_15"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        info["loadavg_1_5_15"] = None
    from qftjax.optional import import_optional
    info["python_control"] = import_optional("control", "the verify_speed benchmark's python-control baseline").__version__
    return info


def _load() -> list | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _time_ours(cfg, ts, n_random, seed, n_freq, flag: bool, n_warm: int) -> tuple:
    """(first in-process call s, warm call times s, the last result) of one configuration."""
    t0 = time.perf_counter()
    res = run_ours(cfg, ts, n_random, seed, n_freq, nyquist_cross_check=flag)
    first = time.perf_counter() - t0
    warm = []
    for _ in range(n_warm):
        t0 = time.perf_counter()
        res = run_ours(cfg, ts, n_random, seed, n_freq, nyquist_cross_check=flag)
        warm.append(time.perf_counter() - t0)
    return first, warm, res


def run(quick: bool = False) -> dict:
    import qftjax
    qftjax.enable_x64()
    from qftjax.plant_verdicts import plant_verdicts
    from qftjax.uncertainty import n_samples
    from qftjax.verify import verification_samples

    sz = sizes(quick)
    cfg, ts, n_random, seed = problem(sz["n_plants"])
    n_freq = sz["n_freq"]
    machine_before = _machine()

    # ---- ours, each configuration: the first call in this process, then warm calls (the
    # default configuration first: its first call is this process's first verify call)
    timing = {}
    for name, flag in CONFIGURATIONS.items():
        la0 = _load()
        first, warm, res = _time_ours(cfg, ts, n_random, seed, n_freq, flag, 2 if quick else 3)
        timing[name] = {"first_call_in_process_s": first, "warm_runs_s": warm, "warm_s": min(warm),
                        "result": res, "loadavg_before_after": [la0, _load()]}
    res = timing["default_poles"]["result"]
    samples = verification_samples(cfg.plant, ts, n_random, seed)
    N = n_samples(samples)

    # ---- python-control on a subset (two sizes), extrapolated linearly
    ref_v = PythonControlVerifier(cfg, n_freq)
    sub = _subset(samples, sz["n_ref"])
    n_ref = n_samples(sub)
    half = {k: v[::2] for k, v in sub.items()}
    n_half = n_samples(half)
    la0 = _load()
    t0 = time.perf_counter()
    ref_v.run(half)
    t_half = time.perf_counter() - t0
    _reset_times()
    t0 = time.perf_counter()
    ref = ref_v.run(sub)
    t_ref = time.perf_counter() - t0
    la_pc = [la0, _load()]
    breakdown = {k: v / n_ref for k, v in _PC_TIMES.items()}
    per_plant = t_ref / n_ref
    per_plant_half = t_half / n_half
    t_pc_total = per_plant * N

    # ---- accuracy on the subset, per configuration: plant_verdicts (the same checks per plant)
    # and verify itself on the subset (n_random = 0 is refused by the sampler: one fresh plant is
    # added, and checked by the reference too, untimed)
    parts = qftjax_stability_parts(cfg, sub, n_freq)
    extra = {k: v[-1:] for k, v in verification_samples(cfg.plant, sub, 1, seed).items()}
    ref_verify = ref + ref_v.run(extra)
    configs = {}
    for name, flag in CONFIGURATIONS.items():
        pv = plant_verdicts(cfg.plant, cfg.controller, cfg.prefilter, list(cfg.specs), sub,
                            cfg.frequencies_rad_s, n_freq, cfg.loop, nyquist_cross_check=flag)
        sub_ver = run_ours(cfg, sub, 1, seed, n_freq, nyquist_cross_check=flag)
        acc = compare(ref, pv, sub_ver, ref_verify, parts, sub)
        tm = timing[name]
        cold = cold_time(N, n_freq, flag)
        r = tm["result"]
        configs[name] = {
            "nyquist_cross_check": flag,
            "stability_method": [r.stability["method"], r.discrete.stability["method"]],
            "warm_s": tm["warm_s"], "warm_runs_s": tm["warm_runs_s"],
            "cold_s": cold["cold_s"], "cold": cold,
            "first_call_in_process_s": tm["first_call_in_process_s"],
            "loadavg_1_5_15_before_after": tm["loadavg_before_after"],
            "speedup_warm": t_pc_total / tm["warm_s"],
            "speedup_cold": None if cold["cold_s"] is None else t_pc_total / cold["cold_s"],
            "accuracy": acc, "speedup_counts": bool(acc["agree"]),
            "met": bool(acc["agree"] and t_pc_total / tm["warm_s"] >= TARGET_SPEEDUP),
            "passed": bool(r.to_json()["passed"]),
            "n_unstable": [r.stability["n_unstable"], r.discrete.stability["n_unstable"]],
            "n_pole_nyquist_disagreements": [r.stability.get("n_pole_nyquist_disagreements"),
                                             r.discrete.stability.get("n_pole_nyquist_disagreements")],
        }
    # the two configurations' reports of the full plant set agree (verdicts, worst margins)
    a, b = (timing[n]["result"].to_json() for n in CONFIGURATIONS)
    same = {"passed": a["passed"] == b["passed"]}
    for key, x, y in (("continuous", a, b), ("sampled", a["discrete"], b["discrete"])):
        same[f"{key}_n_unstable"] = x["stability"]["n_unstable"] == y["stability"]["n_unstable"]
        same[f"{key}_worst_margins_db"] = ([q["worst_margin_db"] for q in x["specs"]]
                                           == [q["worst_margin_db"] for q in y["specs"]])
    same["all"] = all(same.values())

    # ---- ours with the step envelope (not in the comparison)
    t0 = time.perf_counter()
    res_step = run_ours(cfg, ts, n_random, seed, n_freq, step_envelope=True)
    t_step = time.perf_counter() - t0

    d = configs["default_poles"]
    c = configs["nyquist_cross_check"]
    t_warm, t_cold, acc = d["warm_s"], d["cold_s"], d["accuracy"]
    ratio = d["speedup_warm"]
    met = d["met"]
    js = res.to_json()

    def fmt(x, f=".2f"):
        return "n/a" if x is None else format(x, f)
    return {
        "size": {"n_plants": N, "n_template_plants": N - n_random, "n_random_plants": n_random,
                 "n_frequencies_requested": n_freq,
                 "n_frequencies_continuous": res.n_frequencies_checked,
                 "n_frequencies_sampled": res.discrete.n_frequencies_checked,
                 "specs": [s.kind for s in cfg.specs], "loop": cfg.loop.to_json(),
                 "checks": ["every spec's worst margin on the dense grid", "closed-loop stability (poles)",
                            "gain and phase margins", ("the same on the sampled loop (Tustin controller "
                                                       "with the derivative filter, ZOH plant, computation delay)")],
                 "qftjax_extra_checks": ("disk margins, own controller/prefilter poles; with nyquist_cross_check "
                                         "also a 6000-point Nyquist count per plant and loop"),
                 "step_envelope_in_timed_comparison": False},
        "configurations": configs,
        "configurations_agree_on_the_full_plant_set": same,
        "qftjax": {"configuration": "default_poles", "warm_s": t_warm, "warm_runs_s": d["warm_runs_s"],
                   "cold_s": t_cold if t_cold is not None else d["first_call_in_process_s"],
                   "cold_note": ("first verify call in a fresh python process (jitted plant-coefficient evaluation "
                                 "compiled there)" if t_cold is not None else
                                 "cold subprocess failed: first verify call in this process"),
                   "warm_s_nyquist_cross_check": c["warm_s"], "cold_s_nyquist_cross_check": c["cold_s"],
                   "with_step_envelope_s": t_step,
                   "passed": bool(js["passed"]), "passed_with_step_envelope": bool(res_step.to_json()["passed"]),
                   "continuous_worst_margins_db": {s["name"]: s["worst_margin_db"] for s in res.specs},
                   "sampled_worst_margins_db": {s["name"]: s["worst_margin_db"] for s in res.discrete.specs},
                   "n_unstable": [res.stability["n_unstable"], res.discrete.stability["n_unstable"]],
                   "min_phase_margin_deg": [res.stability["min_phase_margin_deg"],
                                            res.discrete.stability["min_phase_margin_deg"]]},
        "python_control": {"per_plant_s": per_plant, "per_plant_s_at_half_subset": per_plant_half,
                           "per_plant_ratio_full_to_half_subset": per_plant / per_plant_half,
                           "measured_s": t_ref, "measured_half_subset_s": t_half,
                           "extrapolated_total_s": t_pc_total,
                           "extrapolated_from_n_plants": n_ref, "half_subset_n_plants": n_half,
                           "per_plant_breakdown_s": breakdown,
                           "loadavg_1_5_15_before_after": la_pc,
                           "stability_margins_note": ("sampled loop: python-control's default method='best' "
                                                      "falls back to its 'frd' method (its 'poly' method reports "
                                                      "spurious crossings on this loop): see per_plant_breakdown_s"),
                           "note": ("per-plant python-control loop (TransferFunction, feedback, evaluation at "
                                    "s=jw / z=e^{jwT}, poles, stability_margins, sample_system zoh/tustin), timed "
                                    "on a subset evenly spread over the plant set and EXTRAPOLATED linearly to "
                                    "n_plants; plant-independent parts (controller realisation, Tustin images, "
                                    "weights) built once, outside the timing")},
        "accuracy": acc,
        "speedup_warm": ratio, "speedup_cold": d["speedup_cold"],
        "speedup_warm_nyquist_cross_check": c["speedup_warm"],
        "speedup_cold_nyquist_cross_check": c["speedup_cold"],
        "target_speedup": TARGET_SPEEDUP, "met": met, "met_nyquist_cross_check": c["met"],
        "speedup_counts": bool(acc["agree"]),
        "machine": {**machine_before, "loadavg_after": _machine().get("loadavg_1_5_15")},
        "summary": (f"{N} plants x {res.n_frequencies_checked}/{res.discrete.n_frequencies_checked} freqs: qftjax "
                    f"warm {t_warm:.2f} s (cold {fmt(t_cold)} s), with the Nyquist cross-check warm "
                    f"{c['warm_s']:.2f} s (cold {fmt(c['cold_s'])} s) vs python-control {t_pc_total:.1f} s "
                    f"(extrapolated from {n_ref} plants): {ratio:.1f}x / {c['speedup_warm']:.1f}x (target "
                    f"{TARGET_SPEEDUP:g}x, {'met' if met else 'not met'} / {'met' if c['met'] else 'not met'}); max "
                    f"margin diff {max(acc['continuous']['max_abs_margin_diff_db'], acc['sampled']['max_abs_margin_diff_db']):.2e} dB, "
                    f"verdicts {'agree' if acc['agree'] and c['accuracy']['agree'] else 'DISAGREE'}"),
    }


if __name__ == "__main__":
    import json
    print(json.dumps(run(quick=True), indent=1, default=str))
