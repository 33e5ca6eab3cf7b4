"""Work-precision of the plant integration: mission metrics and final states against a float64
many-substep reference, for 1, 2 and 4 RK4 substeps per 400 Hz attitude tick (issue 23 item 2).

What is flown: the study's own scenarios (``sims.scenarios.run_scenario`` on ``load_study("paper")``:
the same cases, samples, seeds, wind, sensors and navigation as ``qftjax simulate``/``qftjax
run``), with both stacks as the study flies them after its joint tuning's structure additions
([tuning] position_integral, acceleration_feedforward: :func:`flown_study`, the stacks
``experiments.benchmarks.sim_throughput.flown_case`` builds), plus a square-mission Monte Carlo of
``MC_FLIGHTS`` flights drawn as the study draws its 1000. Each setting (``[sim] dtype``,
``substeps``) flies the same study with only those two values replaced.

Same random streams in every setting: the sensor, navigation and turbulence noise are
counter-based draws indexed by (sample key, attitude or position tick, stream) (sims.rng,
sims.rollout.single) and the wind cases come from NumPy generators seeded by the scenario seed;
``substeps`` enters only ``integrate_tick`` (the RK4 step length dt/substeps, with the rotor
commands, wind and disturbance held over the tick), so the draws do not depend on it and the
differences between substep settings are integration error only (float64 vs float32 also
rounds the draws and inputs differently: rounding). The observed convergence order of the float64
settings (``observed_order``, 4 for RK4) is the check that nothing else changes.

Metrics: for every rule metric (attitude and position AAD of every case, the hanging mass's
disturbed-axis peak and recovery time, the Monte Carlo's AAD means) the statistic the study
reports (``run_scenario``'s summary: the mean over the samples that stay ok) per stack, its
absolute error against the reference, and the smallest |qft_fuzzy - arducopter| difference of the
reference run per unit (deg, m, s: ``smallest_stack_difference``, from the study's own samples,
not the Monte Carlo). Final states (position m, attitude deg, velocity m/s, body rates rad/s),
max over samples and stacks, of every flight. Cost: the wall time of every simulate call of the
second (warm) pass, compiled beforehand (small batches: the study's 4-16 samples), and
``cost_probe``: each float32 setting's throughput on one thread (a window of the square mission
on 16 and 256 of the Monte Carlo's flights, interleaved best-of-5 rounds) and the plant alone
(what substeps multiplies; its share of the tick bounds what fewer substeps can save).

Rule (``rule``): the default is the cheapest float32 setting (the study's dtype) whose every rule
metric error is at most ``min(1 % of the smallest stack difference of its unit, 1e-3 deg or
1e-3 m)`` (seconds: 1 % only); ``chosen_substeps`` is None when none passes. ``qftjax bench --only
work_precision`` writes the table; ``quick`` flies a short windy hanging-mass hover on 4 samples.

The flights are observed by wrapping ``sims.scenarios.simulate`` / ``simulate_chunked`` for the
duration of the run (restored after), which records each call's result and wall time; a warm-up
pass ((setting, scenario) tasks of two settings at a time on two threads) compiles every program
first, so the timed pass measures warm runs (``compiles_during_timed_pass`` counts any compile it
still did).
"""
from __future__ import annotations

import contextlib
import inspect
import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np

NAME = "work_precision"
F32 = "float32"
F64 = "float64"
CANDIDATES = ((F32, 1), (F32, 2), (F32, 4))                    # the float32 settings the rule picks from
FULL_SETTINGS = CANDIDATES + ((F64, 1), (F64, 2), (F64, 4), (F64, 16), (F64, 32))
FULL_REFERENCE, FULL_CHECK = (F64, 32), (F64, 16)
QUICK_SETTINGS = CANDIDATES + ((F64, 8), (F64, 16))
QUICK_REFERENCE, QUICK_CHECK = (F64, 16), (F64, 8)
MC_FLIGHTS = 16
PROBE_BATCHES, PROBE_S, PROBE_REPEATS = (16, 256), 2.0, 5     # the cost probe (cost_probe)
REL_TOL = 0.01                                   # 1 % of the smallest stack difference
ABS_CAP = {"deg": 1e-3, "m": 1e-3, "s": math.inf}
QUICK_SCENARIOS = {"disturbance": dict(modes=["hover"], wind=True, n_plants=2, n_wind=2, release_s=0.5,
                                       hang_s=0.5, removal_s=0.5, duration_s=3.0)}


def label(setting) -> str:
    return f"{setting[0]}_x{setting[1]}"


# ------------------------------------------------------------------------------------ the study
def flown_study(study):
    """``study`` with the fuzzy position loops' structure additions that [tuning] switches on
    (the integral path at the config's gain, else optimize.joint.params' default; the reference
    acceleration feedforward at its default): the stacks ``qftjax run`` flies after the joint
    tuning, at the tuning's start (sim_throughput.flown_case; equal leaves to 1e-16)."""
    from optimize.joint import params as pm
    from optimize.joint.config import tuning_config
    tc = tuning_config(study)
    fz = study.fuzzy
    axes = {}
    for a in "xyz":
        ax = getattr(fz, a)
        if tc.position_integral and not ax.integral_gain:
            ax = replace(ax, integral_gain=pm.DEFAULT_INTEGRAL_GAIN[a])
        if tc.acceleration_feedforward and not ax.acceleration_feedforward:
            ax = replace(ax, acceleration_feedforward=pm.DEFAULT_FEEDFORWARD)
        axes[a] = ax
    return replace(study, fuzzy=replace(fz, **axes))


def scenario_overrides(study, quick: bool) -> dict:
    """Scenario -> overrides of its settings: the study's own (the Monte Carlo cut to
    MC_FLIGHTS), or the quick mode's short windy hanging-mass hover."""
    if quick:
        return {k: dict(v) for k, v in QUICK_SCENARIOS.items()}
    from sims.scenarios import SCENARIOS
    return {n: (dict(mc_flights=MC_FLIGHTS) if n == "square" else {}) for n in SCENARIOS}


def setting_study(study, setting, overrides: dict):
    dtype, sub = setting
    scen = tuple((n, s.with_overrides(**overrides[n]) if n in overrides else s) for n, s in study.scenarios)
    return replace(study, sim=replace(study.sim, dtype=dtype, substeps=int(sub)).validate(), scenarios=scen)


# ------------------------------------------------------------------------- observing the flights
_local = threading.local()
BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"   # jax.monitoring's event of an XLA compile
_compiles = {"active": False, "n": 0, "s": 0.0}
_listener_on = False


def _compile_listener(event, duration, **_):
    if event == BACKEND_COMPILE_EVENT and _compiles["active"]:
        _compiles["n"] += 1
        _compiles["s"] += float(duration)


def _recorder(fn, kind):
    sig = inspect.signature(fn)

    def wrapped(*args, **kw):
        import jax
        calls = getattr(_local, "calls", None)
        t0 = time.perf_counter()
        r = fn(*args, **kw)
        jax.block_until_ready(r)
        wall = time.perf_counter() - t0
        if calls is not None:
            b = sig.bind(*args, **kw)
            cfg, params, ctrl = b.arguments["cfg"], b.arguments["params"], b.arguments["ctrl"]
            x = r.final_state
            calls.append(dict(kind=kind, ctrl=type(ctrl.position).__name__, wall_s=wall,
                              plant_steps=int(params.batch_size) * cfg.n_pos * cfg.ratio,
                              batch=int(params.batch_size),
                              status=np.asarray(r.status),
                              pos=np.stack([np.asarray(v, float) for v in x.pos], -1),
                              vel=np.stack([np.asarray(v, float) for v in x.vel], -1),
                              quat=np.stack([np.asarray(v, float) for v in x.quat], -1),
                              omega=np.stack([np.asarray(v, float) for v in x.omega], -1)))
        return r
    return wrapped


@contextlib.contextmanager
def observed():
    """Wrap the simulate calls of ``sims.scenarios`` (restored on exit)."""
    import jax

    import sims.scenarios as sc
    global _listener_on
    if not _listener_on:
        jax.monitoring.register_event_duration_secs_listener(_compile_listener)
        _listener_on = True
    old = sc.simulate, sc.simulate_chunked
    sc.simulate, sc.simulate_chunked = _recorder(old[0], "cases"), _recorder(old[1], "monte_carlo")
    try:
        yield
    finally:
        sc.simulate, sc.simulate_chunked = old


def fly(name: str, study, stacks=None) -> dict:
    """``run_scenario`` of ``study`` (optionally only ``stacks``), recorded: its summary, the
    simulate calls in order and the wall time."""
    from sims.scenarios import run_scenario
    s = study.scenario(name)
    if stacks is not None:
        study = replace(study, scenarios=tuple((n, v.with_overrides(stacks=list(stacks)) if n == name else v)
                                               for n, v in study.scenarios))
    _local.calls = []
    try:
        t0 = time.perf_counter()
        res = run_scenario(name, study)
        wall = time.perf_counter() - t0
        calls = _local.calls
    finally:
        _local.calls = None
    cases = list(res["summary"]["cases"])
    sts = list(stacks or s.stacks)
    n_case = sum(c["kind"] == "cases" for c in calls)
    assert n_case == len(cases) * len(sts), (name, n_case, cases, sts)
    flights = {}
    i = 0
    for c in calls:
        if c["kind"] == "cases":
            case = cases[i // len(sts)]
            i += 1
        else:
            case = "monte_carlo"
        flights[(case, c["ctrl"])] = c
    return dict(summary=res["summary"], flights=flights, wall_s=wall)


# ------------------------------------------------------------------------------------ the metrics
def _ax(v, i):
    return None if v is None else v[i]


def scenario_metrics(name: str, summary: dict, stack_names: dict) -> dict:
    """key -> dict(unit, rule, values {stack: the reported statistic}) for the scenario's summary.
    Rule metrics: attitude AAD (roll, pitch), position AAD (x, y, z, norm; not on the gimbal),
    the hanging mass's disturbed-axis peak and recovery, the Monte Carlo AAD means. Info: the
    other peaks, yaw AAD, step settling and hover recovery times, the estimate's AAD."""
    out: dict = {}

    def put(key, unit, rule, vals: dict):
        vals = {st: None if v is None else float(v) for st, v in vals.items()}
        if any(v is not None for v in vals.values()):
            out[key] = dict(unit=unit, rule=rule, values=vals)
    settings = summary["settings"]
    for case, per in summary["cases"].items():
        m = {st: per[st] for st in stack_names}

        def get(key, i=None, m=m):
            return {st: _ax(v.get(key), i) if i is not None else v.get(key) for st, v in m.items()}
        pre = f"{name}/{case}"
        for i, ax in enumerate(("roll", "pitch")):
            put(f"{pre}/att_aad_deg/{ax}", "deg", True, get("att_aad_deg", i))
            disturbed = name == "disturbance" and i == (1 if settings["rotor"] in (1, 3) else 0)
            put(f"{pre}/att_peak_deg/{ax}", "deg", disturbed, get("att_peak_deg", i))
            put(f"{pre}/tilt_peak_deg/{ax}", "deg", False, get("tilt_peak_deg", i))
        put(f"{pre}/yaw_aad_deg", "deg", False, get("yaw_aad_deg"))
        if case != "gimbal":
            for i, ax in enumerate("xyz"):
                put(f"{pre}/pos_aad_m/{ax}", "m", True, get("pos_aad_m", i))
                put(f"{pre}/pos_aad_est_m/{ax}", "m", False, get("pos_aad_est_m", i))
            put(f"{pre}/pos_aad_norm_m", "m", True, get("pos_aad_norm_m"))
            put(f"{pre}/pos_peak_m", "m", False, get("pos_peak_m"))
        rec = get("recovery_time_s")
        if all(isinstance(r, dict) and "mean" in r for r in rec.values()):
            put(f"{pre}/recovery_time_s", "s", name == "disturbance", {st: r["mean"] for st, r in rec.items()})
        elif all(isinstance(r, dict) for r in rec.values()):
            for amp in next(iter(rec.values())):
                put(f"{pre}/settling_time_s@{amp}deg", "s", False, {st: r[amp]["mean"] for st, r in rec.items()})
    mc = summary.get("monte_carlo")
    if mc:
        for metric, axes, unit in (("att_aad_deg", ("roll", "pitch"), "deg"), ("pos_aad_m", tuple("xyz"), "m")):
            for ax in axes:
                put(f"{name}/monte_carlo/{metric}_mean/{ax}", unit, True,
                    {st: None if mc["stacks"][st].get(metric) is None else mc["stacks"][st][metric][ax]["mean"]
                     for st in stack_names})
    return out


def abs_error(v, r) -> float:
    """|v - r|; 0 when both are the same non-finite value (e.g. both never recovered), inf when
    only one is finite or one is missing."""
    if v is None or r is None:
        return 0.0 if v is None and r is None else math.inf
    if v == r:
        return 0.0
    if not (math.isfinite(v) and math.isfinite(r)):
        return math.inf
    return abs(v - r)


def _quat_angle_deg(q, p):
    """Rotation angle between unit quaternions (w, x, y, z) q and p: 2 atan2(|v|, |w|) of
    conj(q) p (exact near 0, where arccos of the dot product loses the small angles)."""
    w1, v1, w2, v2 = q[..., :1], q[..., 1:], p[..., :1], p[..., 1:]
    w = w1[..., 0] * w2[..., 0] + np.sum(v1 * v2, -1)
    v = w1 * v2 - w2 * v1 - np.cross(v1, v2)
    return np.degrees(2.0 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(w)))


def final_state_error(f: dict, ref: dict) -> dict:
    """Final-state error of one flight set against the reference's (samples ok in both): max and
    mean over samples of |position| (m), attitude angle (deg), |velocity| (m/s), |body rates|."""
    ok = (f["status"] == 0) & (ref["status"] == 0)
    errs = dict(pos_m=np.linalg.norm(f["pos"] - ref["pos"], axis=-1),
                att_deg=_quat_angle_deg(f["quat"], ref["quat"]),
                vel_m_s=np.linalg.norm(f["vel"] - ref["vel"], axis=-1),
                omega_rad_s=np.linalg.norm(f["omega"] - ref["omega"], axis=-1))
    out = {k: dict(max=float(v[ok].max()) if ok.any() else None, mean=float(v[ok].mean()) if ok.any() else None)
           for k, v in errs.items()}
    out.update(n_samples=int(ok.size), n_ok_both=int(ok.sum()),
               status_differs=int(np.sum(f["status"] != ref["status"])))
    return out


# ------------------------------------------------------------------------------------- the run
_WEIGHT = {"square": 0, "disturbance": 1}      # warm-up order: the scenarios with the most programs first


def warm_up(study, group, overrides, names, workers) -> dict:
    """First pass of every (setting, scenario) of ``group`` on ``workers`` threads: compiles the
    programs the timed pass reuses. Two tasks never share a compiled program (each scenario case
    has its own length or mode, each setting its own dtype or substeps), so the threads never
    ask for the same one at once. Returns setting -> scenario -> :func:`fly`'s result."""
    t0 = time.perf_counter()
    tasks = [(s, n) for n in sorted(names, key=lambda n: _WEIGHT.get(n, 2)) for s in group]
    studies = {s: setting_study(study, s, overrides) for s in group}

    def one(t):
        out = fly(t[1], studies[t[0]])
        print(f"    {label(t[0])} warm-up {t[1]} ({time.perf_counter() - t0:.0f} s)", flush=True)
        return out
    with ThreadPoolExecutor(max_workers=workers) as pool:
        res = list(pool.map(one, tasks))
    out: dict = {s: {} for s in group}
    for (s, n), r in zip(tasks, res):
        out[s][n] = r
    return out


def timed_pass(study, setting, overrides, names, stack_names, warm: dict, warm_s: float) -> dict:
    """The timed pass of one setting (the scenarios one after the other, programs compiled by
    :func:`warm_up`): its metrics, flights and cost."""
    st = setting_study(study, setting, overrides)
    load0 = os.getloadavg()
    _compiles.update(active=True, n=0, s=0.0)
    try:
        timed = {n: fly(n, st) for n in names}
    finally:
        _compiles["active"] = False
    load1 = os.getloadavg()
    # the timed pass repeats the warm-up's flights (per-sample keys): bitwise the same final states
    repeat_equal = all(np.array_equal(f[q], timed[n]["flights"][k][q]) for n, w in warm.items()
                       for k, f in w["flights"].items() for q in ("pos", "vel", "quat", "omega"))
    calls = [c for n in names for c in timed[n]["flights"].values()]
    sim_s = sum(c["wall_s"] for c in calls)
    steps = sum(c["plant_steps"] for c in calls)
    mc = [c for n in names for (case, _), c in timed[n]["flights"].items() if case == "monte_carlo"]
    cost = dict(simulate_s=sim_s, plant_steps=steps, plant_steps_per_s=steps / sim_s if sim_s > 0 else None,
                scenario_wall_s={n: timed[n]["wall_s"] for n in names},
                per_stack_simulate_s={sn: sum(c["wall_s"] for c in calls if c["ctrl"] == cls)
                                      for cls, sn in stack_names.items()},
                monte_carlo_plant_steps_per_s=(sum(c["plant_steps"] for c in mc) / sum(c["wall_s"] for c in mc))
                if mc else None,
                warmup_group_incl_compile_s=warm_s, compiles_during_timed_pass=_compiles["n"],
                compile_s_during_timed_pass=_compiles["s"],
                load_average_before=list(load0), load_average_after=list(load1))
    metrics = {}
    for n in names:
        metrics.update(scenario_metrics(n, timed[n]["summary"], list(stack_names.values())))
    flights = {(n, case, stack_names[cls]): c for n in names for (case, cls), c in timed[n]["flights"].items()}
    n_ok = {f"{n}/{case}/{sn}": int(np.sum(c["status"] == 0)) for (n, case, sn), c in flights.items()}
    return dict(setting=setting, metrics=metrics, flights=flights, cost=cost, repeat_bitwise_equal=repeat_equal,
                n_ok=n_ok)


def cost_probe(study, settings, quick: bool, workers: int) -> dict:
    """Cost of each setting, timed apart from the accuracy runs, one thread per flight set: the
    square mission (wind, turbulence, sensors, navigation, both stacks) cut to ``PROBE_S``
    seconds on ``PROBE_BATCHES`` of the Monte Carlo's draws, and the plant alone
    (``integrate_tick`` with the rotor commands held, the part ``substeps`` scales) on the same
    batch and ticks. Compiled first (settings on ``workers`` threads), then ``PROBE_REPEATS``
    interleaved rounds over everything; the best round of each. plant_steps_per_s = batch x
    ticks / time; ``plant_share`` = plant alone / whole tick (the most fewer substeps can save)."""
    import jax

    from sims.environment.wind import make_wind_cases
    from sims.rollout import simulate
    from sims.scenarios import build_stacks, scenario_cases
    from sims.vehicle import Env, hover_state, integrate_tick
    batches, dur, reps = ((8,), 0.2, 2) if quick else (PROBE_BATCHES, PROBE_S, PROBE_REPEATS)
    stacks, _ = build_stacks(study)
    s = study.scenario("square")
    case = scenario_cases("square", s)[0]
    nav = study.navigation if study.navigation.enabled else None

    def args(setting, B):
        cfg = replace(study.sim, dtype=setting[0], substeps=int(setting[1]), duration_s=dur, mode=case.mode,
                      record_every=0, workers=1)
        p = study.vehicle.sample_params(B, seed=s.seed + 101, method=s.sampling, dtype=cfg.jdtype)
        w = make_wind_cases(study.wind, B, cfg.dt_att, seed=s.seed + 102, dtype=cfg.jdtype)
        x0 = jax.vmap(lambda q: hover_state(q, dtype=cfg.jdtype))(p)
        return p, w, cfg, x0
    inputs = {(st, B): args(st, B) for st in settings for B in batches}
    plants = {}

    def plant_fn(setting, B):
        p, _, cfg, x0 = inputs[(setting, B)]
        env = Env.zero(cfg.jdtype)

        def tick(x, _):
            return jax.vmap(lambda q, y: integrate_tick(q, y, y.rotor, env, cfg.dt_att, cfg.substeps,
                                                        unroll=cfg.unroll))(p, x), None
        return jax.jit(lambda x: jax.lax.scan(tick, x, None, length=cfg.n_pos * cfg.ratio)[0])

    def one(setting, B, stack):
        p, w, cfg, x0 = inputs[(setting, B)]
        t0 = time.perf_counter()
        if stack is None:
            r = plants[(setting, B)](x0)
        else:
            r = simulate(p, w, stacks[stack], case.trajectory, case.disturbance, cfg,
                         key=jax.random.key(s.seed + 103), sensors=study.sensors, navigation=nav)
        jax.block_until_ready(r)
        return time.perf_counter() - t0
    for k in inputs:
        plants[k] = plant_fn(*k)
    jobs = [(st, B, k) for st in settings for B in batches for k in (None, *stacks)]
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=workers) as pool:     # a setting's two stacks share one jitted function
        list(pool.map(lambda st: [one(*j) for j in jobs if j[0] == st], settings))
    compile_s = time.perf_counter() - t0
    load0 = os.getloadavg()
    best = dict.fromkeys(jobs, math.inf)
    for _ in range(reps):
        for j in jobs:
            best[j] = min(best[j], one(*j))
    load1 = os.getloadavg()
    ticks = inputs[jobs[0][:2]][2].n_pos * inputs[jobs[0][:2]][2].ratio
    rows = []
    for st in settings:
        for B in batches:
            tot = sum(best[(st, B, k)] for k in stacks)
            rows.append(dict(setting=label(st), dtype=st[0], substeps=st[1], batch=B,
                             plant_steps_per_s=len(stacks) * B * ticks / tot,
                             per_stack_plant_steps_per_s={k: B * ticks / best[(st, B, k)] for k in stacks},
                             best_s={k: best[(st, B, k)] for k in stacks}, plant_alone_s=best[(st, B, None)],
                             plant_share=best[(st, B, None)] * len(stacks) / tot))
    for r in rows:
        base = next((b for b in rows if b["batch"] == r["batch"] and (b["dtype"], b["substeps"])
                     == (study.sim.dtype, study.sim.substeps)), None)
        r["speedup_vs_study_setting"] = None if base is None else r["plant_steps_per_s"] / base["plant_steps_per_s"]
    jax.clear_caches()
    return dict(rows=rows, batches=list(batches), flight_s=dur, ticks=ticks, repeats=reps, compile_s=compile_s,
                load_average_before=list(load0), load_average_after=list(load1),
                definition=("square mission window (wind, turbulence, sensors, navigation), the Monte Carlo's "
                            "draws (seeds +101/+102/+103), sims.rollout.simulate on one thread (workers 1); best "
                            "of the interleaved rounds; plant_steps_per_s of both stacks together = 2 x batch x "
                            "ticks / (sum of the two stacks' best times); plant_alone_s: the same ticks of "
                            "integrate_tick alone (rotor commands held; the work substeps multiplies); "
                            "plant_share = plant_alone_s / mean whole-tick time"))


def smallest_differences(ref_metrics: dict) -> dict:
    """Per unit: the smallest |qft_fuzzy - arducopter| of the reference's rule metrics (the
    study's own samples; the Monte Carlo here is not the study's 1000 flights and is left out)."""
    out: dict = {}
    for k, m in ref_metrics.items():
        if not m["rule"] or "/monte_carlo/" in k:
            continue
        v = list(m["values"].values())
        if any(x is None or not math.isfinite(x) for x in v):
            continue
        d = abs(v[0] - v[1])
        u = m["unit"]
        if u not in out or d < out[u]["difference"]:
            out[u] = dict(difference=d, metric=k, values=m["values"])
    return out


def tolerances(smallest: dict) -> dict:
    return {u: min(REL_TOL * d["difference"], ABS_CAP[u]) for u, d in smallest.items()}


def compare(row: dict, ref: dict, tol: dict) -> dict:
    """Errors of one setting against the reference: per metric (max over stacks of the abs error
    of the reported statistic, the ratio to its unit's tolerance), final states per flight set."""
    per = {}
    for k, m in ref["metrics"].items():
        got = row["metrics"].get(k)
        errs = {st: abs_error(None if got is None else got["values"].get(st), r) for st, r in m["values"].items()}
        e = max(errs.values())
        t = tol.get(m["unit"])
        per[k] = dict(unit=m["unit"], rule=m["rule"], error=e, per_stack=errs,
                      tolerance=t if m["rule"] else None,
                      ratio_to_tolerance=(e / t if t else (0.0 if e == 0 else math.inf)) if m["rule"] and t is not None
                      else None)
    fs = {"/".join(k): final_state_error(f, ref["flights"][k]) for k, f in row["flights"].items()}
    rule = [v for v in per.values() if v["rule"]]
    worst = max(rule, key=lambda v: v["ratio_to_tolerance"]) if rule else None
    by_unit = {}
    for v in rule:
        by_unit[v["unit"]] = max(by_unit.get(v["unit"], 0.0), v["error"])
    fmax = {q: max((d[q]["max"] for d in fs.values() if d[q]["max"] is not None), default=None)
            for q in ("pos_m", "att_deg", "vel_m_s", "omega_rad_s")}
    return dict(setting=label(row["setting"]), dtype=row["setting"][0], substeps=row["setting"][1],
                passes=all(v["ratio_to_tolerance"] <= 1.0 for v in rule),
                worst_metric=None if worst is None else next(k for k, v in per.items() if v is worst),
                worst_ratio_to_tolerance=None if worst is None else worst["ratio_to_tolerance"],
                max_rule_error_by_unit=by_unit, n_rule_metrics_failing=sum(v["ratio_to_tolerance"] > 1.0 for v in rule),
                final_state_max=fmax, status_differs=sum(d["status_differs"] for d in fs.values()),
                metrics=per, final_states=fs, cost=row["cost"], repeat_bitwise_equal=row["repeat_bitwise_equal"])


def choose(rows: list[dict]) -> dict | None:
    """The cheapest passing float32 candidate (by substeps: cost grows with them, see cost)."""
    cands = sorted((r for r in rows if (r["dtype"], r["substeps"]) in CANDIDATES), key=lambda r: r["substeps"])
    return next((r for r in cands if r["passes"]), None)


def observed_order(rows: list[dict], q: str = "pos_m") -> dict:
    """log(e(a) / e(b)) / log(b / a) between consecutive float64 settings a < b of their max
    final-state error ``q`` against the reference (4 for RK4 while integration error dominates)."""
    e = sorted((r["substeps"], r["final_state_max"][q]) for r in rows if r["dtype"] == F64)
    return {f"{a}->{b}": math.log(ea / eb) / math.log(b / a) for (a, ea), (b, eb) in zip(e, e[1:]) if ea and eb}


def run(quick: bool = False) -> dict:
    import jax

    import qftjax
    from sims.scenarios import STACKS, build_stacks
    from sims.study import load_study
    qftjax.enable_x64()
    t_start = time.perf_counter()
    study = flown_study(load_study("paper"))
    stacks, _ = build_stacks(study)
    stack_names = {type(stacks[s].position).__name__: s for s in STACKS}
    overrides = scenario_overrides(study, quick)
    names = list(overrides)
    settings = QUICK_SETTINGS if quick else FULL_SETTINGS
    ref_s, check_s = (QUICK_REFERENCE, QUICK_CHECK) if quick else (FULL_REFERENCE, FULL_CHECK)
    workers = min(2, os.cpu_count() or 1)
    raw = {}
    with observed():
        for g in range(0, len(settings), workers):
            group = settings[g:g + workers]
            t0 = time.perf_counter()
            warm = warm_up(study, group, overrides, names, workers)
            warm_s = time.perf_counter() - t0
            for s in group:
                raw[s] = timed_pass(study, s, overrides, names, stack_names, warm[s], warm_s)
                print(f"  {NAME}: {label(s)} done (simulate {raw[s]['cost']['simulate_s']:.1f} s)", flush=True)
            del warm
            jax.clear_caches()         # the group's compiled programs (memory)
    probe = cost_probe(study, [c for c in settings if c in CANDIDATES], quick, workers)
    ref = raw[ref_s]
    smallest = smallest_differences(ref["metrics"])
    tol = tolerances(smallest)
    rows = [compare(raw[s], ref, tol) for s in settings if s != ref_s]
    check = next(r for r in rows if (r["dtype"], r["substeps"]) == check_s)
    # the reference's own error: RK4's (16 -> 32) halving takes it down ~2^4, so ~check / 15
    converged = check["passes"] and (check["worst_ratio_to_tolerance"] or 0.0) <= 0.1
    chosen = choose(rows)
    reference = dict(setting=label(ref_s), metrics=ref["metrics"], cost=ref["cost"], n_ok=ref["n_ok"],
                     repeat_bitwise_equal=ref["repeat_bitwise_equal"])
    big = max(probe["batches"])
    probe_rate = {p["setting"]: p["plant_steps_per_s"] for p in probe["rows"] if p["batch"] == big}
    probe_speed = {p["setting"]: p["speedup_vs_study_setting"] for p in probe["rows"] if p["batch"] == big}
    table = [{k: r[k] for k in ("setting", "dtype", "substeps", "passes", "worst_metric", "worst_ratio_to_tolerance",
                                "n_rule_metrics_failing", "max_rule_error_by_unit", "final_state_max",
                                "status_differs", "repeat_bitwise_equal")}
             | dict(simulate_s=r["cost"]["simulate_s"], plant_steps_per_s=r["cost"]["plant_steps_per_s"],
                    monte_carlo_plant_steps_per_s=r["cost"]["monte_carlo_plant_steps_per_s"],
                    probe_plant_steps_per_s=probe_rate.get(r["setting"]),
                    probe_speedup_vs_study_setting=probe_speed.get(r["setting"]))
             for r in rows]
    table.append(dict(setting=label(ref_s), dtype=ref_s[0], substeps=ref_s[1], reference=True,
                      simulate_s=ref["cost"]["simulate_s"], plant_steps_per_s=ref["cost"]["plant_steps_per_s"],
                      monte_carlo_plant_steps_per_s=ref["cost"]["monte_carlo_plant_steps_per_s"]))
    study_sub = load_study("paper").sim.substeps
    summ = ", ".join(f"{r['setting']} {'ok' if r['passes'] else 'x'} ({r['worst_ratio_to_tolerance']:.2g} tol"
                     + (f", {probe_speed[r['setting']]:.2f}x speed" if probe_speed.get(r["setting"]) else "") + ")"
                     for r in rows if r["worst_ratio_to_tolerance"] is not None)
    return dict(
        name=NAME, quick=quick, cpu_count=os.cpu_count(), jax_version=jax.__version__,
        load_average=list(os.getloadavg()),
        scenarios={n: dict(study.scenario(n).with_overrides(**overrides[n]).to_dict()) for n in names},
        stacks=("qft_fuzzy: fuzzy position (+ integral path and reference-acceleration feedforward, "
                "[tuning]'s structure at the tuning start) + QFT attitude from [design]; arducopter: "
                "[arducopter] as shipped"),
        settings=[label(s) for s in settings], reference=reference, reference_check=label(check_s),
        reference_converged=converged,
        reference_convergence=dict(check=label(check_s), worst_metric=check["worst_metric"],
                                   worst_ratio_to_tolerance=check["worst_ratio_to_tolerance"],
                                   max_rule_error_by_unit=check["max_rule_error_by_unit"],
                                   final_state_max=check["final_state_max"],
                                   definition="the check setting's errors against the reference; converged "
                                              "when every rule metric error is <= 0.1 of its tolerance (the "
                                              "reference's own error is ~1/15 of the check's for RK4)"),
        smallest_stack_difference=smallest, tolerance=tol,
        rule=dict(definition=f"cheapest float32 setting ({', '.join(label(c) for c in CANDIDATES)}, in "
                             "order of substeps) whose every rule metric error (max over the two stacks of "
                             "|statistic - reference's|) is <= the tolerance of its unit = min("
                             f"{REL_TOL:g} x the smallest |qft_fuzzy - arducopter| of that unit in the "
                             "reference run, 1e-3 deg / 1e-3 m; seconds: the 1 % alone)",
                  rel_tol=REL_TOL, abs_cap={k: (None if math.isinf(v) else v) for k, v in ABS_CAP.items()}),
        chosen_substeps=None if chosen is None else chosen["substeps"],
        chosen_setting=None if chosen is None else chosen["setting"],
        study_substeps=study_sub,
        observed_order=dict(pos_m=observed_order(rows, "pos_m"), att_deg=observed_order(rows, "att_deg")),
        random_streams=("identical in every setting: noise and turbulence are counter-based draws by (sample, "
                        "tick, stream) (sims.rng), the wind cases NumPy draws from the scenario seed; substeps "
                        "only changes the RK4 step inside integrate_tick (inputs held over the tick)"),
        table=table, cost_probe=probe, settings_detail=rows,
        summary=(f"chosen substeps {None if chosen is None else chosen['substeps']} (float32; study has "
                 f"{study_sub}); {summ}"),
        wall_s=time.perf_counter() - t_start,
    )


if __name__ == "__main__":
    import argparse
    import json

    from experiments.output import json_ready
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    print(json.dumps(json_ready({k: v for k, v in run(quick=a.quick).items() if k != "settings_detail"}), indent=1))
