"""``qftjax simulate``: fly one scenario with both controller stacks, write summary.json and plots.

    qftjax simulate --config FILE --scenario step|disturbance|square|hover --out DIR
                    [--n-plants N] [--n-wind W] [--seed S]

Writes ``summary.json`` (metrics per stack and case, settings, config source and hash, versions)
and PNG plots per case: ``<case>_attitude.png`` (roll/pitch vs setpoint), ``<case>_position.png``
(x/y/z vs reference), ``<case>_trajectory_xy.png`` (from above), ``<case>_controls.png`` (rotor
speeds and collective-thrust setpoint). Plots show sample 0 (first plant, first wind case).
"""
from __future__ import annotations

import platform
import time

import numpy as np

from experiments.output import atomic_output_dir, write_json

NAME = "simulate"
HELP = "fly a scenario (step, disturbance, square, hover) with the QFT-fuzzy and ArduCopter stacks"


def add_arguments(p):
    p.add_argument("--config", default="paper", help="TOML file or shipped config name (default: paper)")
    p.add_argument("--scenario", required=True, help="step | disturbance | square | hover")
    p.add_argument("--out", required=True, help="output directory (replaced atomically)")
    p.add_argument("--n-plants", type=int, default=None, help="plants sampled from the vehicle box")
    p.add_argument("--n-wind", type=int, default=None, help="wind cases per plant")
    p.add_argument("--seed", type=int, default=None, help="sampling seed")


def run(args) -> int:
    from qftjax.errors import QFTInputError
    from sims.scenarios import SCENARIOS
    from sims.study import load_study

    if args.scenario not in SCENARIOS:
        raise QFTInputError("--scenario", args.scenario, f"one of {list(SCENARIOS)}")
    for flag, v in (("--n-plants", args.n_plants), ("--n-wind", args.n_wind)):
        if v is not None and v < 1:
            raise QFTInputError(flag, v, "a positive integer")
    if args.seed is not None and args.seed < 0:
        raise QFTInputError("--seed", args.seed, "an integer >= 0")
    cfg = load_study(args.config)                         # the whole file, validated once
    cfg.scenario(args.scenario).with_overrides(n_plants=args.n_plants, n_wind=args.n_wind,
                                               seed=args.seed)   # validate before any heavy work
    with atomic_output_dir(args.out) as tmp:
        summary = simulate_into(cfg, args.scenario, tmp, args.n_plants, args.n_wind, args.seed)
    _print(summary)
    print(f"wrote {args.out}")
    return 0


def simulate_into(cfg, scenario: str, out_dir, n_plants=None, n_wind=None, seed=None) -> dict:
    """Fly ``scenario`` of study ``cfg`` (``sims.study.StudyConfig``; e.g. ``study.with_design(...)``
    for a tuned controller) and write summary.json and plots into the (temporary) ``out_dir``."""
    from sims.scenarios import run_scenario

    t0 = time.time()
    res = run_scenario(scenario, cfg, n_plants, n_wind, seed,
                       progress=lambda m: print(f"  done {m} ({time.time() - t0:.1f} s)"))
    summary = res["summary"]
    import jax
    summary["run"] = dict(config_source=cfg.source, config_sha256=cfg.sha256,
                          wall_time_s=round(time.time() - t0, 2), jax=jax.__version__,
                          numpy=np.__version__, python=platform.python_version())
    write_json(out_dir / "summary.json", summary)
    for case in summary["cases"]:
        _plots(out_dir, case, {st: ser[case] for st, ser in res["series"].items()})
    return summary


def _print(summary):
    for case, out in summary["cases"].items():
        for st, m in out.items():
            if st == "comparison":
                continue
            att = m["att_aad_deg"]
            pos = m["pos_aad_norm_m"]
            print(f"{case:8s} {st:11s} ok {m['n_ok']}/{m['n_samples']}  att AAD "
                  f"{'-' if att is None else np.round(att, 3)} deg  pos AAD "
                  f"{'-' if pos is None else round(pos, 3)} m")


def _plots(out_dir, case, series):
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
    ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_aspect("equal", "datalim")
    ax.legend(fontsize=7)
    save(fig, "trajectory_xy")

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
