"""Monte Carlo robustness certificate of a design: N fresh samples (vehicle from the [vehicle]
box × wind case from [wind]), each checked against every requirement class, in chunks streamed to
a Parquet store, resumable, with identical results for the same seeds whatever the chunk size or
executor (every sample's draws are fixed by its global index).

``CertifyTask`` evaluates one chunk [a, b) and is picklable, so a Ray worker can run it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import jax
import numpy as np

from sims.montecarlo import requirements as R
from sims.montecarlo.config import certify_seeds, check_fresh_seed, excluded_seeds  # noqa: F401 (public here too)

# streams of the certificate's own draws (never those of design or tuning)
_VEHICLE_STREAM, _WIND_STREAM = 0xCE27, 0x3D1D


@lru_cache(maxsize=4)
def _draws(task: "CertifyTask"):
    """Vehicle samples (dict of (n,)) and wind cases for every sample of the run."""
    from sims.environment.wind import make_wind_cases
    study, n, seed = task.study(), task.n, task.seed
    veh = study.vehicle.sample(n, seed=int(np.random.SeedSequence([seed, _VEHICLE_STREAM]).generate_state(1)[0]),
                               method="uniform")
    wseed = int(np.random.SeedSequence([seed, _WIND_STREAM]).generate_state(1)[0])
    wind = make_wind_cases(study.wind, n, study.sim.dt_att, seed=wseed, dtype=study.sim.jdtype)
    calm = make_wind_cases(replace(study.wind, mean_speed_kmh=0.0, mean_speed_spread_kmh=0.0,
                                   turbulence="none", w20_m_s=None, sigma_m_s=None),
                           1, study.sim.dt_att, seed=0, dtype=study.sim.jdtype)
    return veh, wind, calm


@dataclass(frozen=True)
class CertifyTask:
    """Evaluate samples [a, b) of a certification run (picklable: a Ray task)."""

    study_text: str
    study_source: str
    controller: tuple      # (num, den) lists, the certified design
    prefilter: tuple | None
    n: int
    seed: int

    def study(self):
        return _study(self.study_text, self.study_source, self.controller, self.prefilter)

    def __call__(self, a: int, b: int) -> dict:
        study = self.study()
        cfg = study.certify
        veh, wind, calm = _draws(self)
        idx = np.arange(a, b)
        cols = {"sample": idx}
        for k, v in veh.items():
            cols[f"param_{k}"] = np.asarray(v)[idx]
        cols["wind_speed_m_s"] = np.asarray(wind.mean_speed)[idx]
        cols["wind_dir_rad"] = np.asarray(wind.mean_dir)[idx]
        if "frequency" in cfg.requirements:
            cols.update(_frequency(study, {k: np.asarray(v)[idx] for k, v in veh.items()}))
        for cls_name in ("step", "hanging_mass", "square"):
            if cls_name in cfg.requirements:
                cols.update(_time_domain(study, cls_name, veh, wind, calm, idx, self.seed))
        cols["passed"] = R.overall(cols, cfg.requirements)
        return cols


@lru_cache(maxsize=2)
def _study(text, source, controller, prefilter):
    from qftjax.config import parse_toml
    from qftjax.linear.tf import TransferFunction
    from sims.study import parse_study
    st = parse_study(parse_toml(text, source), text=text, source=source)
    C = TransferFunction(np.asarray(controller[0], float), np.asarray(controller[1], float))
    F = None if prefilter is None else TransferFunction(np.asarray(prefilter[0], float),
                                                        np.asarray(prefilter[1], float))
    return st.with_design(C, F)


def _frequency(study, veh: dict) -> dict:
    from qftjax.plant_verdicts import TOL_DB, plant_verdicts
    p, cfg = study.problem, study.certify
    samples = {k: veh[k] for k in p.plant.box.names}
    loop = study.loop if cfg.check_sampled_loop else None
    v = plant_verdicts(p.plant, p.controller, p.prefilter, p.specs, samples, p.frequencies_rad_s,
                       p.verification.n_frequencies, loop)
    out = {}
    for part in v:
        d = v[part]
        ok = d["stable"] & (d["phase_margin_deg"] >= cfg.min_phase_margin_deg)
        for name, m in d["margins_db"].items():
            out[f"freq_{part}_{name}_margin_db"] = m
            ok &= m >= cfg.freq_margin_db - TOL_DB
        out[f"freq_{part}_phase_margin_deg"] = d["phase_margin_deg"]
        out[f"freq_{part}_stable"] = d["stable"]
        out[f"freq_{part}_ok"] = ok
    if "sampled" not in v:
        out["freq_sampled_ok"] = np.ones(len(next(iter(samples.values()))), bool)
    return out



def _time_domain(study, cls_name, veh, wind, calm, idx, seed) -> dict:
    from sims.scenarios import build_stacks, scenario_cases, tracking_envelope
    from sims.vehicle.params import make_params
    cfg = study.certify
    scen = {"step": "step", "hanging_mass": "disturbance", "square": "square"}[cls_name]
    s = study.scenario(scen)
    stacks, _ = build_stacks(study)
    stack = stacks["qft_fuzzy"]
    out = {}
    for c in scenario_cases(scen, s):
        if cls_name == "hanging_mass" and c.name != "gimbal":
            continue
        windy, ev = c.windy, c.events
        simcfg = replace(study.sim,
                         duration_s=math.ceil(c.duration_s * study.sim.pos_rate_hz - 1e-9) / study.sim.pos_rate_hz,
                         mode=c.mode, record_every=0 if cls_name == "square" else 1,
                         turbulence=study.sim.turbulence and windy)
        params = make_params({k: np.asarray(v)[idx] for k, v in veh.items()}, frame=study.vehicle.frame,
                             dtype=study.sim.jdtype)
        w = jax.tree_util.tree_map(lambda x: x[idx], wind) if windy else \
            jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x), idx.size, axis=0), calm)
        r = _simulate(params, w, stack, c.trajectory, c.disturbance, simcfg, study.sensors, seed, idx,
                      study.certify.chunk_size)
        ok = R.status_ok(r.status)
        if cls_name == "step":
            viol = R.step_envelope_violation(r.series, ev, s["step_s"], s["axis"],
                                             tracking_envelope(study.problem.specs))
            out["step_envelope_violation"] = viol
            out["step_envelope_ok"] = ok & (viol <= cfg.step_envelope_tol)
            out["step_status_ok"] = ok
        elif cls_name == "hanging_mass":
            peak, rec = R.hanging_mass_metrics(r.series, ev["onset"], s["rotor"], cfg.hanging_recovery_fraction)
            out["hanging_peak_deg"], out["hanging_recovery_s"] = peak, rec
            out["hanging_peak_ok"] = ok & (peak <= cfg.hanging_peak_deg)
            out["hanging_recovery_ok"] = ok & (rec <= cfg.hanging_recovery_s)
            out["hanging_status_ok"] = ok
        else:
            pos = np.asarray(r.metrics["pos_mae_m"])
            att = np.degrees(np.asarray(r.metrics["att_mae_rad"]))
            sat = np.asarray(r.metrics["sat_fraction"])
            for i, a in enumerate("xyz"):
                out[f"square_pos_aad_{a}_m"] = pos[:, i]
            for i, a in enumerate(("roll", "pitch")):
                out[f"square_att_aad_{a}_deg"] = att[:, i]
            out["square_sat_fraction"] = sat
            out["square_pos_ok"] = ok & np.all(pos <= np.asarray(cfg.square_pos_aad_m), axis=1)
            out["square_att_ok"] = ok & np.all(att <= np.asarray(cfg.square_att_aad_deg), axis=1)
            out["square_sat_ok"] = ok & (sat <= cfg.max_sat_fraction)
            out["square_status_ok"] = ok
        out[f"{cls_name}_status"] = np.asarray(r.status)
    return out


_JIT: dict = {}


def _simulate(params, wind, stack, traj, dist, simcfg, sensors, seed, idx, pad_to):
    """One compiled rollout per case for chunks padded to ``pad_to`` samples; sample i's noise
    is fold_in(key(seed), i) for its global index i, so chunking never changes a result."""
    from sims.rollout import check_inputs, reference_table, rollout
    check_inputs(params, wind, simcfg, dist)
    n = idx.size
    n_dev = jax.local_device_count()
    size = -(-max(pad_to, n) // n_dev) * n_dev          # a multiple of the device count
    take = np.minimum(np.arange(size), n - 1)
    pad = lambda t: jax.tree_util.tree_map(lambda a: np.asarray(a)[take], t)  # noqa: E731
    tab = reference_table(traj, simcfg)
    key = (simcfg, sensors, size)
    fn = _JIT.get(key)
    if fn is None:
        fn = jax.jit(lambda p, w, c, r, d, k, ids: rollout(p, w, c, r, d, simcfg, k, sensors, None, ids))
        _JIT[key] = fn
    ids = np.asarray(idx)[take]
    p, w = pad(params), pad(wind)
    if n_dev > 1:   # shard the chunk's samples across the local devices (SPMD over the batch axis)
        mesh = jax.sharding.Mesh(np.array(jax.local_devices()), ("sample",))
        shard = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("sample"))
        p, w, ids = jax.tree_util.tree_map(lambda a: jax.device_put(a, shard), (p, w, ids))
    r = fn(p, w, stack, tab, dist, jax.random.key(seed), ids)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:n], r)


def run_certificate(study, n: int, seed: int, store, executor: str = "local", address: str | None = None,
                    progress=None, num_cpus: int | None = None) -> dict:
    """Evaluate every missing chunk of ``store`` (a :class:`~sims.montecarlo.store.ChunkStore`),
    then read all samples back in order. ``progress(done, n, failures)`` after each chunk."""
    from sims.montecarlo.executors import run_tasks
    p = study.problem
    C = (tuple(np.asarray(p.controller.num, float).tolist()), tuple(np.asarray(p.controller.den, float).tolist()))
    F = None if p.prefilter is None else (tuple(np.asarray(p.prefilter.num, float).tolist()),
                                          tuple(np.asarray(p.prefilter.den, float).tolist()))
    task = CertifyTask(study.text, study.source, C, F, n, seed)
    import qftjax
    from sims.montecarlo.store import IncompleteStore
    for attempt in range(3):   # a chunk failing its check when read back is recomputed (twice at most)
        ranges = store.missing(n, study.certify.chunk_size)   # invalid chunks: reported, missing
        done = n - sum(b - a for a, b in ranges)
        fails = int(np.sum(~np.asarray(store.read().get("passed", np.zeros(0, bool)), bool))) if done else 0
        if progress is not None:
            progress(done, n, fails)
        for a, b, cols in run_tasks(task, ranges, executor, address, num_cpus, setup=qftjax.enable_x64):
            store.write(a, b, cols)
            done += b - a
            fails += int(np.sum(~np.asarray(cols["passed"], bool)))
            if progress is not None:
                progress(done, n, fails)
        try:
            return store.read(n)
        except IncompleteStore:
            if attempt == 2:
                raise
    raise AssertionError("unreachable: the last attempt returns or raises")


def failures_by_requirement(cols: dict, classes) -> dict:
    out = {}
    for c in classes:
        for name in R.REQUIREMENTS[c]:
            if name in cols:
                out[name] = int(np.sum(~np.asarray(cols[name], bool)))
    return out


def hanging_mass_histories(study, n: int, seed: int, samples) -> dict:
    """Time histories (t, disturbed-axis attitude error in deg) of the gimbal hanging mass for the
    given global sample indices, re-simulated exactly as in the run (same draws and keys)."""
    from sims.scenarios import build_stacks, scenario_cases
    from sims.vehicle.params import make_params
    p = study.problem
    C = (tuple(np.asarray(p.controller.num, float).tolist()), tuple(np.asarray(p.controller.den, float).tolist()))
    F = None if p.prefilter is None else (tuple(np.asarray(p.prefilter.num, float).tolist()),
                                          tuple(np.asarray(p.prefilter.den, float).tolist()))
    task = CertifyTask(study.text, study.source, C, F, n, seed)
    veh, _, calm = _draws(task)
    idx = np.asarray(samples, int)
    s = study.scenario("disturbance")
    case = next(c for c in scenario_cases("disturbance", s) if c.name == "gimbal")
    simcfg = replace(study.sim,
                     duration_s=math.ceil(case.duration_s * study.sim.pos_rate_hz - 1e-9) / study.sim.pos_rate_hz,
                     mode=case.mode, record_every=1, turbulence=False)
    params = make_params({k: np.asarray(v)[idx] for k, v in veh.items()}, frame=study.vehicle.frame,
                         dtype=study.sim.jdtype)
    w = jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x), idx.size, axis=0), calm)
    stack = build_stacks(study)[0]["qft_fuzzy"]
    r = _simulate(params, w, stack, case.trajectory, case.disturbance, simcfg, study.sensors, seed, idx,
                  study.certify.chunk_size)
    ax = 1 if s["rotor"] in (1, 3) else 0
    t = np.asarray(r.series["t"], float)
    t = t[0] if t.ndim == 2 else t
    err = np.degrees(np.asarray(r.series["euler"])[..., ax] - np.asarray(r.series["sp"])[..., ax])
    return dict(t=t, error_deg=err, samples=idx, onset_s=case.events["onset"])
