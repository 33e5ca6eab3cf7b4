"""How much attitude tracking does the tracking spec's upper bound TU allow? Attitude AAD on the
square mission against the bandwidth of TU.

For each scale k the study replaces the configuration's tracking upper bound by the
frequency-scaled TU_k(s) = TU(s/k) (same overshoot and shape, bandwidth × k; TL unchanged), takes
the start design the joint tuning would take for that problem (the config's [design] if it
verifies, else the QFT tuner's), keeps its controller and the config's fuzzy position controllers,
and makes the prefilter as fast as the bounds allow: the start prefilter's roots × ``SPEED_UP``,
projected onto the prefilter set that satisfies every QFT bound of the TU_k problem (continuous
and sampled loop, the nearest point: :meth:`optimize.joint.qft.QFTConstraint.project`). That
prefilter is checked by the classical verifier and flown on the tuning's validation square flights
(validation seed: never the test or certificate flights). Reported per k: TU's −3 dB bandwidth, attitude AAD
(deg), estimate-based position AAD (m), the verdict, and ArduCopter's attitude AAD on the same
flights for reference.

Usage: python -m experiments.studies.tracking_bandwidth [--config paper] [--scales 0.625,0.8125,1,1.25]
[--out DIR]
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

UPPER_LINE = re.compile(r"^upper\s*=.*$", re.M)
SPEED_UP = 3.0          # target: the start prefilter's roots × this, projected inside the bounds


def scaled_upper(num, den, k: float) -> tuple[list, list]:
    """Coefficients (descending powers) of TU(s/k) for TU = num/den, normalised to a monic den."""
    num = np.trim_zeros(np.asarray(num, float), "f")
    den = np.trim_zeros(np.asarray(den, float), "f")
    n = den.size - 1
    # TU(s/k) = Σ b_i (s/k)^(m-i) / Σ a_j (s/k)^(n-j); multiply through by k^n
    b = num * k ** (n - (num.size - 1) + np.arange(num.size))
    a = den * k ** np.arange(den.size)
    return (b / a[0]).tolist(), (a / a[0]).tolist()


def bandwidth_rad_s(num, den) -> float:
    """−3 dB frequency of |num/den| relative to its DC gain (rad/s; log grid, 1e-2 … 1e3)."""
    w = np.logspace(-2, 3, 20001)
    h = np.abs(np.polyval(num, 1j * w) / np.polyval(den, 1j * w))
    below = np.flatnonzero(h < h[0] / math.sqrt(2))
    return float(w[below[0]]) if below.size else math.inf


def study_text(text: str, num, den) -> str:
    """The config text with its tracking spec's ``upper`` line replaced."""
    if len(UPPER_LINE.findall(text)) != 1:
        raise ValueError("the configuration needs exactly one tracking spec with an 'upper = ...' line")
    return UPPER_LINE.sub(f"upper = {{ num = {json.dumps(num)}, den = {json.dumps(den)} }}", text, count=1)


def run(config: str = "paper", scales=(0.625, 0.8125, 1.0, 1.25), progress: bool = False) -> dict:
    import qftjax
    qftjax.enable_x64()
    from optimize.joint import params as pm
    from optimize.joint import qft as qf
    from optimize.joint import train as tr
    from optimize.joint.config import tuning_config
    from qftjax.config import parse_toml
    from sims.study import load_study, parse_study
    base = load_study(config)
    spec = next(s for s in base.problem.specs if s.kind == "tracking")
    tcfg = replace(tuning_config(base), qft="prefilter", qft_start="auto")
    samples = qf.template_samples(base.problem.plant, tcfg.n_sobol, 0)
    rows = []
    for k in scales:
        num, den = scaled_upper(spec.upper.num, spec.upper.den, float(k))
        text = study_text(base.text, num, den)
        study = parse_study(parse_toml(text, f"{base.source} (TU x{k:g})"), text=text, source=base.source)
        start = qf.start_design(study, "auto", samples, progress)
        P = tr.build_problem(study, tcfg, start=start)
        th = P.theta0
        thq = np.asarray(P.template.qft_theta(th))
        nC = th["qft"]["controller"].shape[0]
        target = thq.copy()
        target[nC:] += math.log(SPEED_UP) * P.template.prefilter_structure.frequency_mask()
        x, rec = P.constraint.project(target, thq, tr.qft_free_mask(th, "prefilter"))
        th_k = tr.with_qft_theta(th, x)
        C, F = pm.design_values(th_k, P.template)
        ver = qf.summary(qf.verify_design(study, C, F, P.samples))
        sets = tr.eval_sets(P, "validation")
        sq = [s for s in sets if s.geo.name == "square"]
        _, m = tr.evaluate(P, P.template.stack(th_k), sq)
        _, m_ac = tr.evaluate(P, P.arducopter, sq)
        rows.append({"tu_scale": float(k), "tu_num": num, "tu_den": den,
                     "tu_bandwidth_rad_s": bandwidth_rad_s(num, den),
                     "prefilter": {"num": F.num.tolist(), "den": F.den.tolist()},
                     "projection": rec, "verified": ver["passed"],
                     "attitude_aad_deg": m["square"]["attitude_aad_deg"],
                     "position_aad_est_m": m["square"].get("position_aad_est_m"),
                     "arducopter_attitude_aad_deg": m_ac["square"]["attitude_aad_deg"]})
        if progress:
            print(json.dumps({k2: rows[-1][k2] for k2 in ("tu_scale", "tu_bandwidth_rad_s", "verified",
                                                            "attitude_aad_deg")}), file=sys.stderr)
    return {"config": base.source, "speed_up": SPEED_UP, "seed_validation": tcfg.seed_validation, "rows": rows,
            "definition": "attitude AAD = mean |roll, pitch - setpoint| (deg) on the validation square "
                          "flights; per TU scale k: TU(s/k), that problem's start controller, its start "
                          "prefilter's roots x SPEED_UP projected inside the QFT bounds of that problem, "
                          "config fuzzy controllers"}


def plot(result: dict, path: Path) -> None:
    from matplotlib.figure import Figure
    rows = result["rows"]
    fig = Figure(figsize=(6, 4))
    ax = fig.add_subplot(1, 1, 1)
    bw = [r["tu_bandwidth_rad_s"] for r in rows]
    ax.plot(bw, [r["attitude_aad_deg"] for r in rows], "o-", label="QFT-fuzzy (fastest prefilter in the bounds)")
    for r, b in zip(rows, bw):
        if not r["verified"]:
            ax.plot(b, r["attitude_aad_deg"], "rx", ms=10)
    ax.axhline(rows[0]["arducopter_attitude_aad_deg"], color="k", ls="--", label="ArduCopter as shipped")
    ax.set_xlabel("TU bandwidth (rad/s, −3 dB)")
    ax.set_ylabel("attitude AAD (deg)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.studies.tracking_bandwidth")
    ap.add_argument("--config", default="paper")
    ap.add_argument("--scales", default="0.625,0.8125,1,1.25")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    scales = [float(s) for s in a.scales.split(",")]
    res = run(a.config, scales, progress=True)
    text = json.dumps(res, indent=1)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "tracking_bandwidth.json").write_text(text + "\n")
        plot(res, out / "tracking_bandwidth.png")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
