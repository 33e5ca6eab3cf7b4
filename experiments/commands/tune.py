"""``qftjax tune``: joint robust tuning of the fuzzy position controllers and the QFT attitude
design through the simulator (``optimize.joint``), judged on held-out test flights."""
from __future__ import annotations

NAME = "tune"
COMPILE_CACHE = True     # the CLI adds --compile-cache DIR / --no-compile-cache (on by default)
HELP = ("Joint tuning: fuzzy breakpoints/universes + QFT controller/prefilter through the simulator, "
        "under the QFT bounds; tuning.json, tuned.toml, plots")


def add_arguments(p):
    p.add_argument("--config", default="paper", help="TOML file or shipped config name (default: paper)")
    p.add_argument("--out", required=True, help="output directory (tuning.json, tuned.toml, plots, checkpoint)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pkl (same config)")
    p.add_argument("--steps", type=int, default=None, help="override [tuning] steps")
    p.add_argument("--position-integral", choices=("on", "off"), default=None,
                   help="override [tuning] position_integral")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from dataclasses import replace

    from optimize.compile_cache import enable
    from optimize.joint import tune_study
    from optimize.joint.config import tuning_config
    from qftjax.errors import QFTInputError
    from sims.study import load_study
    enable(args.compile_cache)
    study = load_study(args.config)
    tcfg = tuning_config(study)                     # validated before anything runs
    if args.steps is not None:
        if args.steps < 1:
            raise QFTInputError("--steps", args.steps, "an integer >= 1")
        tcfg = replace(tcfg, steps=args.steps)
    if args.position_integral is not None:
        tcfg = replace(tcfg, position_integral=args.position_integral == "on")
    res = tune_study(study, args.out, progress=not args.no_progress, resume=args.resume, tuning=tcfg)
    t, req = res["test"], res["requirements"]
    fmt = lambda v: "n/a" if v is None else f"{v:.3g}"  # noqa: E731
    est = "position_aad_est_m" if t["tuned"].get("position_aad_est_m") is not None else "position_aad_m"
    what = "estimate-based position AAD" if est == "position_aad_est_m" else "position AAD"
    print(f"{study.name}: test {what} untuned {fmt(t['untuned'][est])} m -> tuned "
          f"{fmt(t['tuned'][est])} m (ArduCopter {fmt(t['arducopter'][est])} m; true position "
          f"{fmt(t['tuned']['position_aad_m'])} vs {fmt(t['arducopter']['position_aad_m'])} m, navigation floor "
          f"{fmt(t['tuned'].get('navigation_error_m'))} m); "
          f"attitude AAD {fmt(t['tuned']['attitude_aad_deg'])} deg (ArduCopter "
          f"{fmt(t['arducopter']['attitude_aad_deg'])}); verifier {'PASSED' if res['verification']['passed'] else 'FAILED'}; "
          f"results in {args.out}")
    return 0 if req["verifier_passed"] else 1
