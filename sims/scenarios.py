"""The paper's flight scenarios, each flown by both controller stacks on sampled plants × wind cases.

Scenarios (``SCENARIOS``): ``step`` (gimbal attitude steps, 5°/15°/25° by default), ``disturbance``
(the hanging mass, on the gimbal and in free hover), ``square`` (8-waypoint square at 5 m in wind),
``hover`` (position hold in wind). Stacks: ``qft_fuzzy`` (fuzzy position + QFT attitude) and
``arducopter`` (AC_PosControl + AC_AttitudeControl as shipped). Both fly the *same* reference
(same trajectory generator, same speed and acceleration), so the comparison is fair.

``run_scenario(name, study, n_plants=, n_wind=, seed=)`` (``study``: a ``sims.study.StudyConfig``)
returns ``{"summary": JSON-able dict, "series": {stack: {case: numpy arrays of sample 0}}}``.
Settings are the study's typed ``[scenarios.<name>]`` (:func:`scenario_settings`, defaults in
``DEFAULTS``; one frozen :class:`ScenarioSettings` subclass per scenario) on top of its
``vehicle``, ``wind``, ``sensors``, ``sim``, ``loop``, ``fuzzy``, ``attitude``, ``arducopter``
sections and the design's controller, prefilter and tracking spec. :func:`scenario_cases` gives a
scenario's cases (:class:`ScenarioCase`: trajectory, disturbance, wind, length, events), the one
description every flier of a scenario uses (certificate, worst case, joint tuning).

Metrics per stack and case (means over samples whose status is ok; peaks are maxima over them):
``att_aad_deg`` (roll, pitch) mean |angle − attitude setpoint|; ``pos_aad_m`` (x, y, z) mean
|position − reference|; ``pos_aad_norm_m`` mean Euclidean distance; ``att_peak_deg``,
``pos_peak_m``; ``recovery_time_s`` (definition per scenario in the summary); ``sat_fraction``
(fraction of ticks with a rotor at a speed limit); ``status`` counts.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import jax
import numpy as np

from sims.controllers import arducopter as ac
from sims.controllers.qft_attitude import QFTAttitudeController
from sims.environment.disturbances import Disturbance, hanging_mass
from sims.environment.wind import make_wind_cases
from sims.rollout import STATUS_OK, ControllerStack, cross, n_workers, simulate, simulate_chunked, status_counts
from sims.scenario_settings import (  # noqa: F401  (re-exported: the settings, no JAX)
    DEFAULTS,
    SCENARIOS,
    SETTINGS_TYPES,
    STACKS,
    DisturbanceSettings,
    HoverSettings,
    ScenarioSettings,
    SquareSettings,
    StepSettings,
    load_param_file,
    scenario_settings,
)
from sims.scurve import SCurveTrajectory, square_scurve_reference
from sims.trajectory import Trajectory, TrajectoryBuilder, square_waypoints
from sims.vehicle.params import GRAVITY


def build_stacks(study) -> tuple[dict, dict]:
    """Both controller stacks of a study; also returns notes (e.g. unknown .param names)."""
    vehicle = study.vehicle
    nom = vehicle.nominal_dict()
    veh = dict(mass=nom["mass"], arm=nom["arm"], b=nom["b"], d=nom["d"],
               omega_max=nom["omega_max"], frame=vehicle.frame)
    fuzzy = study.fuzzy.build()
    from sims.controllers.limits import authority
    att = study.attitude.with_torque_limits(authority(**veh)["torque_max_nm"])
    qft = QFTAttitudeController.from_config(att, study.loop, study.problem.controller,
                                            study.problem.prefilter)
    notes = {}
    if study.arducopter.param_file is not None:
        notes["arducopter_param_file_unknown"] = list(study.arducopter.param_file_unknown)
    pos, att_ac = ac.from_config(study.arducopter, veh)
    return {"qft_fuzzy": ControllerStack(fuzzy, qft),
            "arducopter": ControllerStack(pos, att_ac)}, notes


@dataclass(frozen=True)
class ScenarioCase:
    """One case of a scenario, as every flier of it (scenarios, certificate, worst case, joint
    tuning) flies it."""

    name: str                  # the case: "gimbal", "hover" or "square"
    mode: str                  # SimConfig.mode: "gimbal" or "free"
    trajectory: Trajectory | SCurveTrajectory
    disturbance: Disturbance
    windy: bool                # flown in the [wind] cases (else calm)
    duration_s: float          # flight length before rounding to the position rate
    events: dict               # step: {"steps": [{"t", "amp_deg"}]}; disturbance, hover:
                               # {"onset": s}; square: {"waypoints": [[x, y, z], ...]}


def scenario_cases(name: str, settings: ScenarioSettings | Mapping[str, Any]) -> list[ScenarioCase]:
    """The cases of scenario ``name`` with ``settings`` (its :class:`ScenarioSettings` or their
    :meth:`~ScenarioSettings.to_dict`), in flying order."""
    s = settings
    out = []
    if name == "step":
        tb = TrajectoryBuilder((0.0, 0.0, 1.0)).attitude(0.0, 0.0, s["lead_s"])
        events, t = [], s["lead_s"]
        for a in s["amplitudes_deg"]:
            r = math.radians(a)
            roll, pitch = (r, 0.0) if s["axis"] == "roll" else (0.0, r)
            tb.attitude(roll, pitch, s["step_s"]).attitude(0.0, 0.0, s["step_s"])
            events.append(dict(t=t, amp_deg=a))
            t += 2 * s["step_s"]
        out.append(ScenarioCase("gimbal", "gimbal", tb.build(), Disturbance(), False, t,
                                dict(steps=events)))
    elif name == "disturbance":
        dist = hanging_mass(s["mass_kg"], s["string_m"], s["rotor"], s["release_s"], s["hang_s"],
                            s["removal_s"])
        onset = s["release_s"] + math.sqrt(2 * s["string_m"] / GRAVITY)
        for m in s["modes"]:
            z = 1.0 if m == "gimbal" else s["z_m"]
            tb = TrajectoryBuilder((0.0, 0.0, z))
            tb = tb.attitude(0.0, 0.0, s["duration_s"]) if m == "gimbal" else tb.hold(s["duration_s"])
            out.append(ScenarioCase(m, "gimbal" if m == "gimbal" else "free", tb.build(), dist,
                                    bool(s["wind"]) and m == "hover", s["duration_s"],
                                    dict(onset=onset)))
    elif name == "square":
        # AUTO-mode reference (AC_WPNav S-curves, WPNAV_JERK/WPNAV_RADIUS blending) for both stacks
        tr: Trajectory | SCurveTrajectory = square_scurve_reference(
            s, jerk=s["jerk_m_s3"], radius=s["radius_m"], corner=s["corner"])
        wps = [[0.0, 0.0, s["z_m"]]] + [list(map(float, w))
                                        for w in square_waypoints(s["side_m"], s["z_m"])]
        out.append(ScenarioCase("square", "free", tr, Disturbance(), True, tr.duration,
                                dict(waypoints=wps)))
    else:
        tr = TrajectoryBuilder((0.0, 0.0, s["z_m"])).hold(s["duration_s"]).build()
        out.append(ScenarioCase("hover", "free", tr, Disturbance(), True, s["duration_s"],
                                dict(onset=0.0)))
    return out


def _last_exceed(t, err, band, t0):
    """Time after t0 of the last sample with err > band (0 if none; inf if still outside at the
    end of the window, i.e. not settled)."""
    idx = np.flatnonzero((err > band) & (t >= t0))
    if idx.size and idx[-1] == t.size - 1:
        return math.inf
    return float(t[idx[-1]] - t0) if idx.size else 0.0


def _recovery(name, case, ev, s, t, att_err, pos_err_norm):
    """Recovery times (B,) and the definition used."""
    B = att_err.shape[0]
    if name == "step":
        ax = 0 if s["axis"] == "roll" else 1
        per = {}
        for e in ev["steps"]:
            band = s["band"] * math.radians(abs(e["amp_deg"]))
            win = (t >= e["t"]) & (t < e["t"] + s["step_s"])
            per[str(e["amp_deg"])] = np.array([_last_exceed(t[win], np.abs(att_err[b, win, ax]), band,
                                                            e["t"])
                                               for b in range(B)])
        return per, (f"settling time: after each step, last time |{s['axis']} - reference| exceeds "
                     f"{100 * s['band']:.0f} % of the step (within the {s['step_s']} s hold; inf "
                     "= not settled)")
    if name == "square":
        return None, "not applicable (no discrete event; see the deviation metrics)"
    if case == "hover" and name == "hover":
        band = np.maximum(0.1 * pos_err_norm.max(axis=1), 0.25)
        rec = np.array([_last_exceed(t, pos_err_norm[b], band[b], 0.0) for b in range(B)])
        return rec, ("from the wind onset at t = 0: last time the position error exceeds "
                     "max(10 % of its peak, 0.25 m) (inf = still outside at the end)")
    mag = np.abs(att_err[..., 1 if s["rotor"] in (1, 3) else 0])
    band = np.maximum(0.1 * mag.max(axis=1), math.radians(1.0))
    rec = np.array([_first_below_after_peak(t, mag[b], band[b], ev["onset"]) for b in range(B)])
    return rec, ("from the string going taut: first time after the peak that the disturbed-axis "
                 "attitude error falls below max(10 % of its peak, 1 deg) (the paper's "
                 "attenuation time; inf if never within the run)")


def _first_below_after_peak(t, err, band, t0):
    sel = t >= t0
    tt, ee = t[sel], err[sel]
    k = int(np.argmax(ee))
    idx = np.flatnonzero(ee[k:] <= band)
    return float(tt[k + idx[0]] - t0) if idx.size else math.inf


# [RECON] tracking envelope of sims/configs/reconstruction.md, used when the config has no
# tracking spec
_TU = ([20.0 / 3.0, 64.0], [1.0, 12.8, 64.0])
_TL = ([100.0], [1.0, 17.0, 80.0, 100.0])


def tracking_envelope(specs=None):
    """(TU, TL) as (num, den) from the first tracking spec of ``specs`` (typed
    ``qftjax.specs.Spec``), else the [RECON] models (sims/configs/reconstruction.md)."""
    for sp in specs or ():
        if sp.kind == "tracking":
            return ((np.asarray(sp.upper.num, float), np.asarray(sp.upper.den, float)),
                    (np.asarray(sp.lower.num, float), np.asarray(sp.lower.den, float)))
    return _TU, _TL


def _envelope(ev, s, t, att_err, sp, ok, env):
    """Per step: normalised response vs the step responses of TU and TL (the paper's check)."""
    from scipy import signal
    ax = 0 if s["axis"] == "roll" else 1
    out = {}
    for e in ev["steps"]:
        amp = math.radians(e["amp_deg"])
        win = (t > e["t"]) & (t <= e["t"] + s["step_s"])
        tau = np.asarray(t[win], float) - e["t"]
        grid = np.linspace(0.0, tau[-1], 4 * tau.size + 1)
        hi = np.interp(tau, grid, signal.step(env[0], T=grid)[1])
        lo = np.interp(tau, grid, signal.step(env[1], T=grid)[1])
        y = (att_err[:, win, ax] + sp[:, win, ax]) / amp           # normalised angle
        viol = np.maximum(np.maximum(y - hi, lo - y), 0.0).max(axis=1)
        out[str(e["amp_deg"])] = dict(max_violation=_peak(viol, ok),
                                      inside_fraction=float(np.mean(viol[ok] <= 0.02))
                                      if ok.any() else None)
    return out


def _stat(v, ok):
    v = np.asarray(v, float)
    if not ok.any():
        return None
    return v[ok].mean(axis=0).tolist()


def _peak(v, ok):
    v = np.asarray(v, float)
    return v[ok].max(axis=0).tolist() if ok.any() else None


def run_scenario(name: str, study, n_plants: int | None = None, n_wind: int | None = None,
                 seed: int | None = None, progress=None) -> dict:
    """Fly scenario ``name`` of ``study`` (``sims.study.StudyConfig``) with both stacks; see the
    module docstring for the result."""
    s = study.scenario(name).with_overrides(n_plants=n_plants, n_wind=n_wind, seed=seed)
    vehicle, wind_cfg, sensors, base = study.vehicle, study.wind, study.sensors, study.sim
    stacks, notes = build_stacks(study)
    nav = getattr(study, "navigation", None)
    nav = nav if nav is not None and nav.enabled else None
    env = tracking_envelope(study.problem.specs)
    params = vehicle.sample_params(s["n_plants"], seed=s["seed"], method=s["sampling"],
                                   dtype=base.jdtype)
    summary = dict(scenario=name, settings=s.to_dict(), notes=notes, cases={},
                   reference_speed_m_s=s.get("speed_m_s"), reference=(
                       "both stacks follow the same reference trajectory (same waypoints, speed "
                       "and acceleration limit); ArduCopter's WPNAV_SPEED is not used for the "
                       "reference so the comparison is fair" + (
                           "; square: the jerk-limited S-curve AUTO mode plans (sims.scurve: "
                           "speed_m_s = WPNAV_SPEED, accel_m_s2 = WPNAV_ACCEL, jerk_m_s3 = "
                           "WPNAV_JERK, corners blended within radius_m = WPNAV_RADIUS), "
                           "position, velocity and acceleration fed to both position loops"
                           if name == "square" else "")),
                   navigation=_nav_summary(nav),
                   provenance="vehicle, uncertainty, wind, fuzzy and QFT defaults are [RECON] "
                              "reconstructions (sims/configs/reconstruction.md), not the paper's "
                              "numbers")
    series: dict[str, dict[str, dict[str, np.ndarray]]] = {st: {} for st in s["stacks"]}
    for c in scenario_cases(name, s):
        case, windy, ev = c.name, c.windy, c.events
        cfg = replace(base, duration_s=_round_duration(c.duration_s, base.pos_rate_hz), mode=c.mode,
                      record_every=1, turbulence=base.turbulence and windy)
        wc = wind_cfg if windy else replace(wind_cfg, mean_speed_kmh=0.0, mean_speed_spread_kmh=0.0,
                                            turbulence="none", w20_m_s=None, sigma_m_s=None)
        n_w = s["n_wind"] if windy else 1
        wind = make_wind_cases(wc, n_w, cfg.dt_att, seed=s["seed"] + 1, dtype=base.jdtype)
        p, w = cross(params, wind)
        case_out = {}
        for st in s["stacks"]:
            r = simulate(p, w, stacks[st], c.trajectory, c.disturbance, cfg,
                         key=jax.random.key(s["seed"]), sensors=sensors, navigation=nav)
            r = jax.tree_util.tree_map(np.asarray, r)
            case_out[st] = _metrics(name, case, ev, s, r, env)
            ser = r.series
            series[st][case] = {k: np.asarray(v[0]) for k, v in ser.items()}
            if progress is not None:
                progress(f"{name}/{case}/{st}")
        case_out["comparison"] = _compare(case_out)
        summary["cases"][case] = case_out
        if ev.get("waypoints"):
            summary["waypoints_m"] = ev["waypoints"]
    mc = None
    if name == "square" and s["mc_flights"] > 0:
        c = scenario_cases(name, s)[0]
        cfg = replace(base, duration_s=_round_duration(c.duration_s, base.pos_rate_hz), mode=c.mode)
        mc = monte_carlo(s, study, stacks, c.trajectory, cfg, nav, progress)
        summary["monte_carlo"] = {k: v for k, v in mc.items() if k != "flights"}
    summary["tables"] = paper_tables(summary)
    return dict(summary=summary, series=series, monte_carlo=mc)


def _nav_summary(nav) -> dict:
    from dataclasses import asdict
    if nav is None:
        return dict(enabled=False, note="position loops read true position/velocity plus the "
                    "[sensors] white noise")
    return dict(enabled=True, config=asdict(nav), provenance="every [navigation] value [RECON]",
                note="both stacks' position loops read the navigation estimate (GPS 5 Hz with "
                     "Gauss-Markov bias, baro, IMU, per-axis Kalman filter: sims.navigation); "
                     "pos_* metrics are against the true position, pos_*_est against the "
                     "estimate (what a GPS/EKF-based flight log records)")


def monte_carlo(s, study, stacks, traj, cfg, nav, progress=None) -> dict:
    """``mc_flights`` flights per stack, each its own plant (the [vehicle] box, ``sampling``) and
    wind case ([wind]: mean speed, direction, turbulence), paired index by index; per-axis AAD
    (against truth) mean and spread over the flights that stay ok. Runs in shards of
    ``ceil(n / workers)`` samples (one per core)."""
    import time
    n = s["mc_flights"]
    params = study.vehicle.sample_params(n, seed=s["seed"] + 101, method=s["sampling"],
                                         dtype=cfg.jdtype)
    wind = make_wind_cases(study.wind, n, cfg.dt_att, seed=s["seed"] + 102, dtype=cfg.jdtype)
    cfg = replace(cfg, chunk_size=max(1, -(-n // n_workers(cfg))), turbulence=cfg.turbulence)
    out = dict(n_flights=n, sampling=s["sampling"], duration_s=cfg.duration_s,
               definition="per flight: mean over the flight of |roll|, |pitch| - setpoint (deg) "
                          "and |x|, |y|, |z| - reference (m, against the true position); "
                          "statistics over the flights with status ok",
               stacks={}, flights={})
    for st in s["stacks"]:
        t0 = time.time()
        r = simulate_chunked(params, wind, stacks[st], traj, None, cfg,
                             key=jax.random.key(s["seed"] + 103), sensors=study.sensors,
                             navigation=nav)
        wall = time.time() - t0
        ok = np.asarray(r.status) == STATUS_OK
        att = np.degrees(np.asarray(r.metrics["att_mae_rad"], float))
        pos = np.asarray(r.metrics["pos_mae_m"], float)
        per = {}
        for metric, v, axes in (("att_aad_deg", att, ("roll", "pitch")),
                                ("pos_aad_m", pos, ("x", "y", "z"))):
            vv = v[ok]
            per[metric] = {ax: dict(mean=float(vv[:, i].mean()), std=float(vv[:, i].std(ddof=1))
                                    if vv.shape[0] > 1 else 0.0,
                                    p05=float(np.percentile(vv[:, i], 5)),
                                    p50=float(np.percentile(vv[:, i], 50)),
                                    p95=float(np.percentile(vv[:, i], 95)))
                           for i, ax in enumerate(axes)} if vv.size else None
        out["stacks"][st] = dict(status=status_counts(r.status), n_ok=int(ok.sum()),
                                 wall_time_s=round(wall, 2), workers=n_workers(cfg), **per)
        out["flights"][st] = dict(att_aad_deg=att, pos_aad_m=pos, ok=ok)
        if progress is not None:
            progress(f"square/monte_carlo/{st} ({n} flights, {wall:.1f} s)")
    return out


def _round_duration(d, rate):
    return math.ceil(d * rate - 1e-9) / rate


def _metrics(name, case, ev, s, r, env) -> dict:
    ser = r.series
    t = np.asarray(ser["t"])
    t = t[0] if t.ndim == 2 else t
    ok = np.asarray(r.status) == STATUS_OK
    from qftjax.errors import require_finite  # a sample flagged ok must have finite metrics
    for key in ("att_mae_rad", "pos_mae_m", "sat_fraction"):
        require_finite(r.metrics[key], f"simulate {name}/{case}", f"metric {key} of a sample with status ok", ok)
    att_err = ser["euler"][..., :2] - ser["sp"][..., :2]         # (B, T, 2)
    pos_err = ser["pos"] - ser["ref_pos"]                          # (B, T, 3)
    pnorm = np.linalg.norm(pos_err, axis=-1)
    rec, rec_def = _recovery(name, case, ev, s, t, att_err, pnorm)
    rec_out: dict[str, Any] | None
    if isinstance(rec, dict):
        rec_out = {k: dict(mean=_stat(v, ok), max=_peak(v, ok),
                           n_recovered=int(np.sum(np.isfinite(v[ok])))) for k, v in rec.items()}
    elif rec is None:
        rec_out = None
    else:
        rec_out = dict(mean=_stat(rec, ok), max=_peak(rec, ok),
                       n_recovered=int(np.sum(np.isfinite(rec[ok]))))
    m = r.metrics
    yaw_err = np.abs(np.mod(ser["euler"][..., 2] + np.pi, 2 * np.pi) - np.pi)   # yaw ref = 0
    extra = dict(yaw_aad_deg=_deg(_stat(yaw_err.mean(1), ok)),
                 yaw_peak_deg=_deg(_peak(yaw_err.max(1), ok)),
                 tilt_peak_deg=_deg(_peak(np.abs(ser["euler"][..., :2]).max(1), ok)),
                 pos_peak_axis_m=_peak(np.abs(pos_err).max(1), ok))
    if "est_pos" in ser:
        est_err = ser["est_pos"] - ser["ref_pos"]
        extra.update(pos_aad_est_m=_stat(np.abs(est_err).mean(1), ok),
                     pos_aad_norm_est_m=_stat(np.linalg.norm(est_err, axis=-1).mean(1), ok),
                     pos_peak_est_m=_peak(np.linalg.norm(est_err, axis=-1).max(1), ok),
                     nav_err_aad_m=_stat(np.abs(ser["est_pos"] - ser["pos"]).mean(1), ok))
    if name == "step":
        extra["envelope"] = _envelope(ev, s, t, att_err, ser["sp"], ok, env)
        extra["envelope_definition"] = (
            "normalised step response y/step vs the unit-step responses of TL and TU (tracking "
            "spec of the config); max_violation = max distance outside [TL, TU]; inside_fraction "
            "= share of samples within 0.02 (sensor noise allowance) of the envelope")
    return dict(**extra,
        n_samples=int(ok.size), n_ok=int(ok.sum()), status=status_counts(r.status),
        att_aad_deg=_deg(_stat(m["att_mae_rad"], ok)), att_peak_deg=_deg(_peak(np.abs(att_err).max(1), ok)),
        pos_aad_m=_stat(m["pos_mae_m"], ok), pos_aad_norm_m=_stat(pnorm.mean(1), ok),
        pos_peak_m=_peak(pnorm.max(1), ok), sat_fraction=_stat(m["sat_fraction"], ok),
        recovery_time_s=rec_out, recovery_definition=rec_def)


# The paper's flight results (square mission in wind, five flights per stack): one number per
# quantity survives (the per-axis tables were lost), reported in the tables' ``mean`` column.
PAPER_FLIGHT = {"qft_fuzzy": dict(att_aad_deg=0.51, pos_aad_m=0.66),
                "arducopter": dict(att_aad_deg=1.28, pos_aad_m=1.05)}
TABLE_AXES = ("roll", "pitch", "yaw", "x", "y", "z")


def paper_tables(summary) -> list[dict]:
    """Rows of the per-axis tables in the paper's layout (axes roll, pitch, yaw, x, y, z; None =
    not applicable): ``source`` ("paper flight" or "simulation [RECON] config"), ``case``,
    ``stack``, ``metric``, the six axes and ``mean`` (the mean over the row's axes, or the
    paper's single number)."""
    rows = []

    def row(source, case, stack, metric, vals=None, mean=None):
        d = dict(source=source, case=case, stack=stack, metric=metric,
                 **{a: None for a in TABLE_AXES})
        for a, v in (vals or {}).items():
            d[a] = None if v is None else float(v)
        got = [d[a] for a in TABLE_AXES if d[a] is not None and math.isfinite(d[a])]
        d["mean"] = float(mean) if mean is not None else (float(np.mean(got)) if got else None)
        rows.append(d)
    sim = "simulation ([RECON] configuration)"
    for case, out in summary["cases"].items():
        for st, m in out.items():
            if st == "comparison":
                continue
            ad, pk = m.get("att_aad_deg"), m.get("att_peak_deg")
            if ad is not None:
                row(sim, case, st, "att_aad_deg", dict(roll=ad[0], pitch=ad[1], yaw=m["yaw_aad_deg"]))
                row(sim, case, st, "att_peak_deg", dict(roll=pk[0], pitch=pk[1], yaw=m["yaw_peak_deg"]))
                tp = m["tilt_peak_deg"]
                row(sim, case, st, "tilt_peak_deg", dict(roll=tp[0], pitch=tp[1]))
            if m.get("pos_aad_m") is not None and case != "gimbal":
                row(sim, case, st, "pos_aad_m", dict(zip("xyz", m["pos_aad_m"])))
                row(sim, case, st, "pos_peak_m", dict(zip("xyz", m["pos_peak_axis_m"])))
                if m.get("pos_aad_est_m") is not None:
                    row(sim, case, st, "pos_aad_est_m", dict(zip("xyz", m["pos_aad_est_m"])))
            rec = m.get("recovery_time_s")
            if isinstance(rec, dict) and "mean" in rec and rec["mean"] is not None:
                row(sim, case, st, "recovery_time_s", mean=rec["mean"])
            elif isinstance(rec, dict):
                for amp, v in rec.items():
                    if isinstance(v, dict) and v.get("mean") is not None:
                        row(sim, case, st, f"settling_time_s@{amp}deg", mean=v["mean"])
            for amp, v in (m.get("envelope") or {}).items():
                if v.get("max_violation") is not None:
                    row(sim, case, st, f"envelope_violation@{amp}deg", mean=v["max_violation"])
    mc = summary.get("monte_carlo")
    if mc:
        for st, d in mc["stacks"].items():
            for metric, axes in (("att_aad_deg", ("roll", "pitch")), ("pos_aad_m", tuple("xyz"))):
                if d.get(metric) is None:
                    continue
                for stat in ("mean", "std", "p95"):
                    row(sim, "square_monte_carlo", st, f"{metric}_{stat}",
                        {a: d[metric][a][stat] for a in axes})
    if summary["scenario"] == "square":
        for st, d in PAPER_FLIGHT.items():
            for metric, v in d.items():
                row("paper flight data (5 flights; per-axis values lost)", "square", st, metric,
                    mean=v)
    return rows


def _deg(v):
    return None if v is None else (np.degrees(np.asarray(v))).tolist()


def _compare(case_out) -> dict:
    q, a = case_out.get("qft_fuzzy"), case_out.get("arducopter")
    if not q or not a:
        return {}
    out = {}
    for k in ("att_aad_deg", "pos_aad_norm_m"):
        if q[k] is None or a[k] is None:
            continue
        qv, av = np.mean(q[k]), np.mean(a[k])
        out[k] = dict(qft_fuzzy=float(qv), arducopter=float(av),
                      reduction_percent=float(100 * (1 - qv / av)) if av > 0 else None)
    return out
