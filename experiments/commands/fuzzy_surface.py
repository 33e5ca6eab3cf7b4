"""``qftjax fuzzy-surface``: export the fuzzy position controllers' definitions and control surfaces.

Per controller (x → pitch, y → roll, z → thrust) writes ``fuzzy_<axis>.json`` (resolved
membership functions in normalised and physical units, rule table, gains, defuzzification),
``fuzzy_<axis>_surface.csv`` (output on an N×N grid of (error, rate) spanning the input
universes; the y file has both u_y and the roll command flown, roll = −u_y) and ``fuzzy_<axis>_surface.png``; plus ``config.json`` (source, hash, resolved config).
"""
from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np

import qftjax
from experiments.output import atomic_output_dir, write_json
from qftjax.errors import QFTInputError

NAME = "fuzzy-surface"
HELP = "Export the fuzzy position controllers: membership functions, rule tables, control surfaces."

_AXES = {
    # axis: (command, output unit, physical output per controller unit, command relation)
    "x": ("pitch", "deg", 180.0 / math.pi, "pitch = +u_x (body-x error, velocity error)"),
    "y": ("roll", "deg", 180.0 / math.pi, "roll = -u_y (body-y error, velocity error)"),
    "z": ("thrust", "N", 1.0, "thrust = u_z (world-z error, velocity error)"),
}


_INFERENCE = {
    "centroid": "Mamdani: min AND, min implication, max aggregation, centroid",
    "bisector": "Mamdani: min AND, min implication, max aggregation, bisector (midpoint of a "
                "zero-area stretch)",
    "centre_of_sums": "Mamdani: min AND, min implication, sum aggregation (centre of sums: each "
                      "rule's clipped consequent counted separately, overlaps summed)",
}


def _csv_header(axis, unit):
    """Surface CSV columns. y: the controller output u_y and the roll command flown, −u_y."""
    if axis == "y":
        return ["error_m", "rate_m_s", f"u_y_{unit}", f"roll_command_{unit}"]
    return ["error_m", "rate_m_s", f"output_{unit}"]


def add_arguments(parser):
    parser.add_argument("--config", default=None,
                        help="TOML config file (reads [fuzzy] and the [vehicle] mass); "
                             "default: the shipped paper study")
    parser.add_argument("--out", required=True, help="output directory (replaced atomically)")
    parser.add_argument("--points", type=int, default=101,
                        help="grid points per input (default 101)")


def _load(path):
    """(typed [fuzzy] with the thrust-universe mass resolved, source, sha256)."""
    from qftjax.config import parse_toml, read_config_text, text_sha256
    from sims.study import STUDY_PRESETS, parse_sections
    if path is None:
        text, source = read_config_text("paper", STUDY_PRESETS)
    else:
        if not Path(path).is_file():
            raise QFTInputError("--config", str(path), "an existing TOML file")
        text, source = read_config_text(str(path), STUDY_PRESETS)
    raw = parse_toml(text, source)
    return parse_sections(raw, ("vehicle", "fuzzy"))["fuzzy"], source, text_sha256(text)


def _variable(bp, gain, offset, unit, scale, lo=None, hi=None):
    """JSON description of one variable; physical value = (offset + gain·normalised)·scale."""
    from qftjax.fuzzy import LABELS, mf_vertices
    bp_n = np.asarray(bp, float)
    phys = lambda v: (offset + gain * v) * scale  # noqa: E731
    mfs = {}
    for k, (a, b, c, d) in enumerate(mf_vertices(bp_n, lo, hi)):
        kind = "left_shoulder" if k == 0 else "right_shoulder" if k == 4 else "triangle"
        mfs[LABELS[k]] = {"type": kind, "vertices_normalised": [a, b, c, d],
                          "vertices": [phys(v) for v in (a, b, c, d)]}
    return {"unit": unit, "breakpoints_normalised": bp_n.tolist(),
            "breakpoints": [phys(v) for v in bp_n], "membership_functions": mfs}


def describe(axis, ctrl, range_e, range_r):
    from qftjax.fuzzy import LABELS, universe
    command, unit, scale, relation = _AXES[axis]
    out_lo, out_hi = (float(v) for v in universe(ctrl.out_bp, *ctrl.out_range))
    g_out, off = float(ctrl.out_gain), float(ctrl.out_offset)
    err = _variable(ctrl.err_bp, 1.0 / float(ctrl.err_gain), 0.0, "m", 1.0)
    err["universe"] = [-range_e, range_e]
    rate = _variable(ctrl.rate_bp, 1.0 / float(ctrl.rate_gain), 0.0, "m/s", 1.0)
    rate["universe"] = [-range_r, range_r]
    out = _variable(ctrl.out_bp, g_out, off, unit, scale, out_lo, out_hi)
    out["universe_normalised"] = [out_lo, out_hi]
    out["universe"] = [(off + g_out * out_lo) * scale, (off + g_out * out_hi) * scale]
    rules = np.asarray(ctrl.rules)
    return {
        "axis": axis, "command": command, "relation": relation,
        "inference": _INFERENCE.get(ctrl.defuzz, _INFERENCE["centroid"]),
        "defuzz": ctrl.defuzz, "error": err, "rate": rate, "output": out,
        "gains": {"err_gain_per_m": float(ctrl.err_gain), "rate_gain_s_per_m": float(ctrl.rate_gain),
                  "out_gain": g_out, "out_offset": off, "out_unit_internal": "rad" if unit == "deg" else "N"},
        "rules": {"rows": "error label", "columns": "rate label", "labels_order": list(LABELS),
                  "indices": rules.tolist(),
                  "labels": [[LABELS[v + 2] for v in row] for row in rules.tolist()]},
        "shoulders": "inputs saturate beyond the outermost breakpoints",
    }


def surface(ctrl, range_e, range_r, n):
    import jax
    e = np.linspace(-range_e, range_e, n)
    r = np.linspace(-range_r, range_r, n)
    E, R = np.meshgrid(e, r, indexing="ij")
    f = jax.jit(jax.vmap(ctrl.__call__))
    out = np.asarray(f(E.ravel(), R.ravel())).reshape(n, n)
    return e, r, out


def _plot(path, axis, e, r, out, unit, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    E, R = np.meshgrid(e, r, indexing="ij")
    fig = plt.figure(figsize=(10, 4.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot_surface(E, R, out, cmap="viridis", linewidth=0, antialiased=True)
    ax.set_xlabel("position error (m)")
    ax.set_ylabel("velocity error (m/s)")
    ax.set_zlabel(f"output ({unit})")
    ax2 = fig.add_subplot(1, 2, 2)
    cs = ax2.contourf(E, R, out, levels=21, cmap="viridis")
    fig.colorbar(cs, ax=ax2, label=f"output ({unit})")
    ax2.set_xlabel("position error (m)")
    ax2.set_ylabel("velocity error (m/s)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args) -> int:
    if not (isinstance(args.points, int) and 2 <= args.points <= 1001):
        raise QFTInputError("--points", args.points, "an integer 2..1001")
    cfg, source, sha = _load(args.config)
    mass = cfg.mass_kg
    ctrl = cfg.build()
    with atomic_output_dir(args.out) as tmp:
        write_json(tmp / "config.json", {
            "source": source, "sha256": sha, "qftjax_version": qftjax.__version__,
            "mass_kg_thrust_universe": mass, "fuzzy": dataclasses.asdict(cfg),
            "provenance": "defaults are the reconstruction [RECON] of "
                          "sims/configs/reconstruction.md, not the paper's numbers"})
        for axis in ("x", "y", "z"):
            c, axc = getattr(ctrl, axis), getattr(cfg, axis)
            command, unit, scale, relation = _AXES[axis]
            write_json(tmp / f"fuzzy_{axis}.json",
                       describe(axis, c, axc.error_range_m, axc.rate_range_m_s))
            e, r, out = surface(c, axc.error_range_m, axc.rate_range_m_s, args.points)
            out = out * scale
            with open(tmp / f"fuzzy_{axis}_surface.csv", "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(_csv_header(axis, unit))
                for i in range(len(e)):
                    for j in range(len(r)):
                        row = [f"{e[i]:.10g}", f"{r[j]:.10g}", f"{out[i, j]:.12g}"]
                        if axis == "y":
                            row.append(f"{-out[i, j]:.12g}")      # roll = -u_y
                        w.writerow(row)
            _plot(tmp / f"fuzzy_{axis}_surface.png", axis, e, r, out, unit,
                  f"fuzzy {axis} → {command} ({relation.split(' (')[0]}; {c.defuzz})")
    print(f"qftjax fuzzy-surface: wrote {args.out} (x, y, z controllers; config {source})")
    return 0
