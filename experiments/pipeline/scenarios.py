"""The paper's flight experiments: fly one scenario (step, disturbance, square, hover) with both
controller stacks, write ``summary.json``, the paper-layout tables and the plots.

:func:`simulate` is ``qftjax simulate`` (one scenario of a config into one output directory);
:func:`simulate_into` writes one scenario's outputs into a directory (the ``simulate_*`` stages of
``qftjax run`` use it through :func:`stage_simulate`).

Outputs: ``summary.json`` (metrics per stack and case, settings, config source and hash, versions),
the per-axis tables in the paper's layout (``tables.json``, ``tables.csv`` with header
``source,case,stack,metric,roll,pitch,yaw,x,y,z,mean``; the paper's flight numbers beside ours,
each row marked with its source) and PNG plots per case: ``<case>_attitude.png`` (roll/pitch vs
setpoint), ``<case>_position.png`` (x/y/z vs reference), ``<case>_trajectory_xy.png`` (from above,
with the waypoints and, with navigation, the estimate), ``<case>_deviation.png`` (per-axis
deviation over time), ``<case>_controls.png`` (rotor speeds and collective-thrust setpoint).
Plots show sample 0 (first plant, first wind case). The square's Monte Carlo adds
``monte_carlo_distributions.png`` and ``monte_carlo_flights.csv`` (per-flight AAD).
"""
from __future__ import annotations

import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from experiments.output import atomic_output_dir, write_json
from experiments.pipeline.records import StageResult

if TYPE_CHECKING:
    from experiments.pipeline.run import Run

SCENARIO_STAGES = ("step", "disturbance", "square", "hover")


@dataclass(frozen=True)
class SimulateRequest:
    """One scenario of a config flown into ``out`` (replaced atomically); None: the config's."""
    scenario: str                 # step | disturbance | square | hover
    out: str
    config: str = "paper"
    n_plants: int | None = None   # plants sampled from the vehicle box
    n_wind: int | None = None     # wind cases per plant
    seed: int | None = None       # sampling seed


def simulate(req: SimulateRequest) -> dict:
    """Check the request, fly the scenario, write its outputs into ``req.out``; the scenario's
    summary (as written to ``summary.json``)."""
    from qftjax.errors import QFTInputError
    from sims.scenarios import SCENARIOS
    from sims.study import load_study

    if req.scenario not in SCENARIOS:
        raise QFTInputError("--scenario", req.scenario, f"one of {list(SCENARIOS)}")
    for flag, v in (("--n-plants", req.n_plants), ("--n-wind", req.n_wind)):
        if v is not None and v < 1:
            raise QFTInputError(flag, v, "a positive integer")
    if req.seed is not None and req.seed < 0:
        raise QFTInputError("--seed", req.seed, "an integer >= 0")
    cfg = load_study(req.config)                         # the whole file, validated once
    cfg.scenario(req.scenario).with_overrides(n_plants=req.n_plants, n_wind=req.n_wind,
                                              seed=req.seed)   # validate before any heavy work
    with atomic_output_dir(req.out) as tmp:
        return simulate_into(cfg, req.scenario, tmp, req.n_plants, req.n_wind, req.seed)


def summary_lines(summary: dict) -> list[str]:
    """One line per case and stack: samples flown, attitude and position AAD."""
    lines = []
    for case, out in summary["cases"].items():
        for st, m in out.items():
            if st == "comparison":
                continue
            att = m["att_aad_deg"]
            pos = m["pos_aad_norm_m"]
            lines.append(f"{case:8s} {st:11s} ok {m['n_ok']}/{m['n_samples']}  att AAD "
                         f"{'-' if att is None else np.round(att, 3)} deg  pos AAD "
                         f"{'-' if pos is None else round(pos, 3)} m")
    return lines


@dataclass(frozen=True)
class ScenarioResult(StageResult):
    """``simulate_<scenario>/stage.json``: which design was flown ("tuned" or "design"), the
    headline metrics per case and stack, the Monte Carlo summary (the square's)."""
    flown: str = "design"
    cases: dict | None = None
    monte_carlo: dict | None = None


def stage_simulate(name: str):
    """The ``simulate_<name>`` stage of ``qftjax run``: ``fly(run, tmp) -> ScenarioResult``, the
    flown study (:meth:`Run.flown_study`) on scenario ``name``."""
    def fly(run: Run, tmp: Path) -> ScenarioResult:
        from experiments.pipeline.tune import TuneResult
        summary = simulate_into(run.flown_study(), name, tmp)
        tune = run.result("tune", TuneResult)
        return ScenarioResult(flown=tune.flown if tune is not None else "design",
                              cases={case: {st: _scenario_headline(m) for st, m in out.items() if st != "comparison"}
                                     for case, out in summary["cases"].items()},
                              monte_carlo=summary.get("monte_carlo"))
    return fly


def _scenario_headline(m: dict) -> dict:
    keys = ("n_samples", "n_ok", "att_aad_deg", "pos_aad_m", "pos_aad_norm_m", "pos_aad_est_m", "nav_err_aad_m",
            "att_peak_deg", "tilt_peak_deg", "recovery_time_s", "recovery_definition", "sat_fraction", "envelope")
    return {k: m[k] for k in keys if k in m}


def simulate_into(cfg, scenario: str, out_dir, n_plants=None, n_wind=None, seed=None) -> dict:
    """Fly ``scenario`` of study ``cfg`` (``sims.study.StudyConfig``; e.g. ``study.with_design(...)``
    for a tuned controller) and write summary.json and plots into the (temporary) ``out_dir``."""
    from sims.scenarios import run_scenario

    t0 = time.time()
    res = run_scenario(scenario, cfg, n_plants, n_wind, seed,
                       progress=lambda m: print(f"  done {m} ({time.time() - t0:.1f} s)"))
    summary = res["summary"]
    import jax
    summary["run"] = {"config_source": cfg.source, "config_sha256": cfg.sha256,
                      "wall_time_s": round(time.time() - t0, 2), "jax": jax.__version__,
                      "numpy": np.__version__, "python": platform.python_version()}
    from experiments.output import provenance
    summary["provenance"] = provenance(cfg, **{f"--seed ({scenario})": seed})
    if scenario == "square":
        summary["position_deviation_measurable_in_flight"] = (
            "the paper's flight logs (ArduPilot dataflash: GPS and the EKF position) record the "
            "estimate, not the truth: their position deviation corresponds to pos_aad_est_m "
            "(estimate vs target); pos_aad_m (truth vs target) is available only in simulation"
            if summary.get("navigation", {}).get("enabled") else
            "navigation disabled: the position loops read true state plus white noise; a flight "
            "log would record an estimate (enable [navigation] for pos_aad_est_m)")
    write_json(out_dir / "summary.json", summary)
    write_tables(out_dir, summary["tables"])
    for case in summary["cases"]:
        _plots(out_dir, case, {st: ser[case] for st, ser in res["series"].items()},
               summary.get("waypoints_m") if scenario == "square" else None)
    if res.get("monte_carlo"):
        _monte_carlo_outputs(out_dir, res["monte_carlo"])
    return summary


TABLE_COLUMNS = ("source", "case", "stack", "metric", "roll", "pitch", "yaw", "x", "y", "z", "mean")


def write_tables(out_dir, rows):
    """``tables.json`` and ``tables.csv`` (header TABLE_COLUMNS; empty cell = not applicable)."""
    import csv
    write_json(out_dir / "tables.json", {"columns": list(TABLE_COLUMNS), "rows": rows})
    with open(out_dir / "tables.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TABLE_COLUMNS)
        for r in rows:
            w.writerow(["" if r.get(c) is None else (f"{r[c]:.6g}" if isinstance(r[c], float)
                                                      else r[c]) for c in TABLE_COLUMNS])


def _monte_carlo_outputs(out_dir, mc):
    import csv

    from matplotlib.figure import Figure
    fl = mc["flights"]
    with open(out_dir / "monte_carlo_flights.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["stack", "flight", "ok", "roll_deg", "pitch_deg", "x_m", "y_m", "z_m"])
        for st, d in fl.items():
            for i in range(d["ok"].shape[0]):
                w.writerow([st, i, int(d["ok"][i]), *(f"{v:.6g}" for v in d["att_aad_deg"][i]),
                            *(f"{v:.6g}" for v in d["pos_aad_m"][i])])
    colors = {"qft_fuzzy": "tab:blue", "arducopter": "tab:red"}
    fig = Figure(figsize=(12, 6))
    axs = fig.subplots(2, 3)
    panels = [("att_aad_deg", 0, "roll AAD (deg)"), ("att_aad_deg", 1, "pitch AAD (deg)"),
              (None, None, None), ("pos_aad_m", 0, "x AAD (m)"), ("pos_aad_m", 1, "y AAD (m)"),
              ("pos_aad_m", 2, "z AAD (m)")]
    for ax, (metric, i, lab) in zip(axs.flat, panels):
        if metric is None:
            ax.axis("off")
            ax.text(0.0, 0.5, f"{mc['n_flights']} flights per stack\nvehicle box x [wind]\n"
                    "(against the true position)", fontsize=9)
            continue
        for st, d in fl.items():
            v = d[metric][d["ok"], i]
            if v.size:
                ax.hist(v, bins=40, alpha=0.5, color=colors.get(st), label=st)
        ax.set_xlabel(lab)
    axs[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "monte_carlo_distributions.png", dpi=90)


def _plots(out_dir, case, series, waypoints=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"qft_fuzzy": "tab:blue", "arducopter": "tab:red"}

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out_dir / f"{case}_{name}.png", dpi=90)
        plt.close(fig)

    fig, axs = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for st, s in series.items():
        for i, lab in enumerate(("roll", "pitch")):
            axs[i].plot(s["t"], np.degrees(s["euler"][:, i]), color=colors[st], label=f"{st}")
            axs[i].plot(s["t"], np.degrees(s["sp"][:, i]), color=colors[st], ls="--", lw=0.8,
                        label=f"{st} setpoint")
            axs[i].set_ylabel(f"{lab} (deg)")
    axs[0].legend(fontsize=7)
    axs[1].set_xlabel("t (s)")
    save(fig, "attitude")

    fig, axs = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    for st, s in series.items():
        for i, lab in enumerate("xyz"):
            axs[i].plot(s["t"], s["pos"][:, i], color=colors[st], label=st)
            axs[i].plot(s["t"], s["ref_pos"][:, i], color="k", ls="--", lw=0.8)
            axs[i].set_ylabel(f"{lab} (m)")
    axs[0].legend(fontsize=7)
    axs[2].set_xlabel("t (s)")
    save(fig, "position")

    fig, ax = plt.subplots(figsize=(5, 5))
    for st, s in series.items():
        ax.plot(s["pos"][:, 0], s["pos"][:, 1], color=colors[st], label=st)
    s0 = next(iter(series.values()))
    ax.plot(s0["ref_pos"][:, 0], s0["ref_pos"][:, 1], "k--", lw=0.8, label="reference")
    for st, s in series.items():
        if "est_pos" in s:
            ax.plot(s["est_pos"][:, 0], s["est_pos"][:, 1], color=colors[st], lw=0.5, ls=":",
                    label=f"{st} estimate")
    if waypoints:
        wp = np.asarray(waypoints)
        ax.plot(wp[:, 0], wp[:, 1], "ks", ms=5, mfc="none", label="waypoints")
    ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_aspect("equal", "datalim")
    ax.legend(fontsize=7)
    save(fig, "trajectory_xy")

    fig, axs = plt.subplots(6, 1, figsize=(8, 10), sharex=True)
    for st, s in series.items():
        att = np.degrees(np.abs(s["euler"][:, :2] - s["sp"][:, :2]))
        yaw = np.degrees(np.abs(np.mod(s["euler"][:, 2] + np.pi, 2 * np.pi) - np.pi))
        pos = np.abs(s["pos"] - s["ref_pos"])
        for i, v in enumerate((att[:, 0], att[:, 1], yaw)):
            axs[i].plot(s["t"], v, color=colors[st], lw=0.7, label=st)
        for i in range(3):
            axs[3 + i].plot(s["t"], pos[:, i], color=colors[st], lw=0.7, label=f"{st} truth")
            if "est_pos" in s:
                axs[3 + i].plot(s["t"], np.abs(s["est_pos"][:, i] - s["ref_pos"][:, i]),
                                color=colors[st], lw=0.5, ls=":", label=f"{st} estimate")
    for ax, lab in zip(axs, ("|roll err| (deg)", "|pitch err| (deg)", "|yaw| (deg)", "|x err| (m)",
                             "|y err| (m)", "|z err| (m)")):
        ax.set_ylabel(lab, fontsize=8)
    axs[0].legend(fontsize=7)
    axs[3].legend(fontsize=7)
    axs[-1].set_xlabel("t (s)")
    save(fig, "deviation")

    fig, axs = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for st, s in series.items():
        for j in range(4):
            axs[0].plot(s["t"], s["rotor"][:, j], color=colors[st], lw=0.7,
                        label=st if j == 0 else None)
        axs[1].plot(s["t"], s["sp"][:, 3], color=colors[st], label=st)
    axs[0].set_ylabel("rotor speed (rad/s)")
    axs[1].set_ylabel("thrust setpoint (N)")
    axs[1].set_xlabel("t (s)")
    axs[0].legend(fontsize=7)
    save(fig, "controls")
