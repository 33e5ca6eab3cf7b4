"""The joint tuning's trade-off between position and attitude tracking: one tuning per attitude-AAD
loss weight (everything else from the config's ``[tuning]``), each judged on the held-out test
flights beside ArduCopter-as-shipped on the same flights.

Per weight: the tuned design's estimate-based position AAD (m), true-position AAD (m), attitude
AAD (deg), hanging-mass peak (deg) and recovery (s) on the test flights, its validation loss and
metrics (the numbers a weight may be chosen on: the test flights only report), whether the
verifier passed the flown design, and every step's minimum QFT bound margin. A plot shows the
test-flight frontier (estimate-based position AAD against attitude AAD) with ArduCopter's point.

Usage: python -m experiments.studies.joint_tradeoff --out DIR [--config paper]
[--attitude-weights 0.25,0.5,1,2] [--steps N]
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

KEYS = ("position_aad_est_m", "position_aad_m", "navigation_error_m", "attitude_aad_deg",
        "hanging_mass_peak_deg", "attenuation_time_s")


def run(out: Path, config: str = "paper", weights=(0.25, 0.5, 1.0, 2.0), steps: int | None = None,
        progress: bool = False) -> dict:
    import qftjax
    qftjax.enable_x64()
    from optimize.compile_cache import enable
    enable()            # $QFTJAX_COMPILE_CACHE: the tunings share their compiled programs
    from optimize.joint import tune_study
    from optimize.joint.config import tuning_config
    from sims.study import load_study
    study = load_study(config)
    base = tuning_config(study)
    rows = []
    for w in weights:
        tc = replace(base, weights=replace(base.weights, attitude_aad=float(w)))
        res = tune_study(study, out / f"attitude_weight_{w:g}", progress=progress, steps=steps, tuning=tc,
                         plots=False)
        best = res["final"]["step"]
        val = next((v for v in res["validation"] if v["step"] == best), None)
        rows.append({"attitude_weight": float(w), "verified": res["verification"]["passed"], "best_step": best,
                     "validation_loss": None if val is None else val["loss"],
                     "validation": None if val is None else val["metrics"],
                     "test": {st: {k: res["test"][st].get(k) for k in KEYS}
                              for st in ("untuned", "start", "tuned", "arducopter")},
                     "min_qft_margin_db": min(h["min_qft_margin_db"] for h in res["history"]),
                     "wall_time_s": res["wall_time_s"]})
        if progress:
            t = rows[-1]["test"]["tuned"]
            print(json.dumps({"attitude_weight": w, **{k: t[k] for k in ("position_aad_est_m", "attitude_aad_deg")}}),
                  file=sys.stderr)
    return {"config": study.source, "seeds": base.seeds, "steps": steps or base.steps, "rows": rows,
            "definition": "test flights (seed_test, never seen by the optimiser): estimate-based position "
                          "AAD = mean |navigation estimate - reference| on the square mission (m); attitude AAD = "
                          "mean |roll, pitch - setpoint| (deg); hanging mass on the gimbal"}


def plot(result: dict, path: Path) -> None:
    from matplotlib.figure import Figure
    rows = result["rows"]
    fig = Figure(figsize=(6, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    x = [r["test"]["tuned"]["attitude_aad_deg"] for r in rows]
    y = [r["test"]["tuned"]["position_aad_est_m"] for r in rows]
    ax.plot(x, y, "o-", label="tuned QFT-fuzzy (attitude weight per point)")
    for r, a, b in zip(rows, x, y):
        ax.annotate(f"{r['attitude_weight']:g}" + ("" if r["verified"] else " (not verified)"), (a, b),
                    textcoords="offset points", xytext=(4, 4), fontsize=8)
    ac = rows[0]["test"]["arducopter"]
    ax.plot([ac["attitude_aad_deg"]], [ac["position_aad_est_m"]], "k*", ms=12, label="ArduCopter as shipped")
    ax.set_xlabel("attitude AAD (deg), test flights")
    ax.set_ylabel("position AAD, estimate vs target (m), test flights")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.studies.joint_tradeoff")
    ap.add_argument("--out", required=True)
    ap.add_argument("--config", default="paper")
    ap.add_argument("--attitude-weights", default="0.25,0.5,1,2")
    ap.add_argument("--steps", type=int, default=None)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res = run(out, a.config, [float(w) for w in a.attitude_weights.split(",")], a.steps, progress=True)
    (out / "joint_tradeoff.json").write_text(json.dumps(res, indent=1) + "\n")
    plot(res, out / "joint_tradeoff.png")
    print(json.dumps([{k: r[k] for k in ("attitude_weight", "verified")} | r["test"]["tuned"] for r in res["rows"]],
                     indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
