"""Monte Carlo robustness certificate of a design: N fresh samples (vehicle from the [vehicle]
box × wind case from [wind]), each checked against every requirement class, in chunks streamed to
a Parquet store, resumable, with identical results for the same seeds whatever the chunk size,
executor or sample count (every sample's draws are fixed by its global index: sample i is drawn
in block i // DRAW_BLOCK, whose draws come from its own seed).

Memory does not grow with the sample count: a chunk draws only the blocks it covers, each result
is written to the store and dropped as it arrives (:func:`run_certificate` with ``collect=False``),
and the certificate's figures are reduced from the store one chunk at a time
(:mod:`sims.montecarlo.reduce`).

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


DRAW_BLOCK = 1024       # samples per block of draws (vehicle, wind): sample i's are block i // DRAW_BLOCK's
DRAWS_SCHEME = f"block{DRAW_BLOCK}"   # part of a run's identity (a store of another scheme is another run)


def _block_seed(seed: int, stream: int, j: int) -> int:
    return int(np.random.SeedSequence([seed, stream, j]).generate_state(1)[0])


@lru_cache(maxsize=4)
def _block(task: "CertifyTask", j: int):
    """Vehicle samples (dict of (DRAW_BLOCK,)) and wind cases (NumPy leaves) of samples
    [j·DRAW_BLOCK, (j+1)·DRAW_BLOCK), whatever the run's sample count."""
    from sims.environment.wind import make_wind_cases
    study, seed = task.study(), task.seed
    veh = study.vehicle.sample(DRAW_BLOCK, seed=_block_seed(seed, _VEHICLE_STREAM, j), method="uniform")
    wind = make_wind_cases(study.wind, DRAW_BLOCK, study.sim.dt_att, seed=_block_seed(seed, _WIND_STREAM, j),
                           dtype=study.sim.jdtype)
    return ({k: np.asarray(v) for k, v in veh.items()},
            jax.tree_util.tree_map(np.asarray, wind))


@lru_cache(maxsize=2)
def _calm(task: "CertifyTask"):
    """The one calm wind case (the cases flown without wind)."""
    from sims.environment.wind import make_wind_cases
    study = task.study()
    calm = make_wind_cases(replace(study.wind, mean_speed_kmh=0.0, mean_speed_spread_kmh=0.0,
                                   turbulence="none", w20_m_s=None, sigma_m_s=None),
                           1, study.sim.dt_att, seed=0, dtype=study.sim.jdtype)
    return jax.tree_util.tree_map(np.asarray, calm)


def _draws(task: "CertifyTask", idx):
    """Vehicle samples (dict of (len(idx),)) and wind cases of the global sample indices ``idx``
    (only the blocks they fall in are drawn), and the calm case."""
    idx = np.asarray(idx, int)
    blocks = np.unique(idx // DRAW_BLOCK)
    parts = [_block(task, int(j)) for j in blocks]
    pos = np.searchsorted(blocks, idx // DRAW_BLOCK) * DRAW_BLOCK + idx % DRAW_BLOCK   # row in the blocks joined
    if len(parts) == 1:
        veh = {k: v[pos] for k, v in parts[0][0].items()}
        wind = jax.tree_util.tree_map(lambda x: x[pos], parts[0][1])
    else:
        veh = {k: np.concatenate([p[0][k] for p in parts])[pos] for k in parts[0][0]}
        wind = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[pos], *[p[1] for p in parts])
    return veh, wind, _calm(task)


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
        idx = np.arange(a, b)
        veh, wind, calm = _draws(self, idx)
        cols = {"sample": idx}
        for k, v in veh.items():
            cols[f"param_{k}"] = v
        cols["wind_speed_m_s"] = np.asarray(wind.mean_speed)
        cols["wind_dir_rad"] = np.asarray(wind.mean_dir)
        if "frequency" in cfg.requirements:
            cols.update(_frequency(study, veh))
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
    """The requirement class's metrics and verdicts for samples ``idx`` (``veh``, ``wind``: theirs)."""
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
        params = make_params(veh, frame=study.vehicle.frame, dtype=study.sim.jdtype)
        w = wind if windy else jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x), idx.size, axis=0), calm)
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
                    progress=None, num_cpus: int | None = None, collect: bool = True) -> dict | None:
    """Evaluate every missing chunk of ``store`` (a :class:`~sims.montecarlo.store.ChunkStore`),
    each written to the store and dropped as it arrives; then (``collect``) read all samples back
    in order, or (``collect=False``, memory independent of ``n``) only check that the store
    covers them and return None: read the store chunk by chunk (``store.iter_chunks(n)``,
    :mod:`sims.montecarlo.reduce`). ``progress(done, n, failures)`` after each chunk."""
    from sims.montecarlo.executors import run_tasks
    task = _task(study, n, seed)
    import qftjax
    from sims.montecarlo.store import IncompleteStore
    for attempt in range(3):   # a chunk failing its check when read back is recomputed (twice at most)
        ranges = store.missing(n, study.certify.chunk_size)   # invalid chunks: reported, missing
        done = n - sum(b - a for a, b in ranges)
        fails = _stored_failures(store, n) if done else 0
        if progress is not None:
            progress(done, n, fails)
        for a, b, cols in run_tasks(task, ranges, executor, address, num_cpus, setup=qftjax.enable_x64):
            store.write(a, b, cols)
            done += b - a
            fails += int(np.sum(~np.asarray(cols["passed"], bool)))
            del cols
            if progress is not None:
                progress(done, n, fails)
        if not collect:
            if not store.missing(n, study.certify.chunk_size):
                return None
            if attempt == 2:
                raise IncompleteStore(f"store {store.root} does not cover samples 0..{n - 1}")
            continue
        try:
            return store.read(n)
        except IncompleteStore:
            if attempt == 2:
                raise
    raise AssertionError("unreachable: the last attempt returns or raises")


def _task(study, n: int, seed: int) -> CertifyTask:
    p = study.problem
    C = (tuple(np.asarray(p.controller.num, float).tolist()), tuple(np.asarray(p.controller.den, float).tolist()))
    F = None if p.prefilter is None else (tuple(np.asarray(p.prefilter.num, float).tolist()),
                                          tuple(np.asarray(p.prefilter.den, float).tolist()))
    return CertifyTask(study.text, study.source, C, F, n, seed)


def _stored_failures(store, n: int) -> int:
    """Failing samples among those of [0, n) already in the store (read one chunk at a time)."""
    fails = 0
    for a, _, cols in store.iter_chunks(columns=["passed"]):
        if a < n:
            fails += int(np.sum(~np.asarray(cols["passed"], bool)[:n - a]))
    return fails


def hanging_mass_histories(study, n: int, seed: int, samples) -> dict:
    """Time histories (t, disturbed-axis attitude error in deg) of the gimbal hanging mass for the
    given global sample indices, re-simulated exactly as in the run (same draws and keys)."""
    from sims.scenarios import build_stacks, scenario_cases
    from sims.vehicle.params import make_params
    idx = np.asarray(samples, int)
    veh, _, calm = _draws(_task(study, n, seed), idx)
    s = study.scenario("disturbance")
    case = next(c for c in scenario_cases("disturbance", s) if c.name == "gimbal")
    simcfg = replace(study.sim,
                     duration_s=math.ceil(case.duration_s * study.sim.pos_rate_hz - 1e-9) / study.sim.pos_rate_hz,
                     mode=case.mode, record_every=1, turbulence=False)
    params = make_params(veh, frame=study.vehicle.frame, dtype=study.sim.jdtype)
    w = jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x), idx.size, axis=0), calm)
    stack = build_stacks(study)[0]["qft_fuzzy"]
    r = _simulate(params, w, stack, case.trajectory, case.disturbance, simcfg, study.sensors, seed, idx,
                  study.certify.chunk_size)
    ax = 1 if s["rotor"] in (1, 3) else 0
    t = np.asarray(r.series["t"], float)
    t = t[0] if t.ndim == 2 else t
    err = np.degrees(np.asarray(r.series["euler"])[..., ax] - np.asarray(r.series["sp"])[..., ax])
    return dict(t=t, error_deg=err, samples=idx, onset_s=case.events["onset"])
