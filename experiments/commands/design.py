"""``qftjax design``: templates, bounds, (tuning), verification, plots for one config."""
from __future__ import annotations

import shutil
from pathlib import Path

from experiments.output import atomic_output_dir

NAME = "design"
HELP = "QFT design of a config: templates, bounds, tuning (if asked), classical verification, plots"


def add_arguments(p):
    p.add_argument("--config", default="paper", help="TOML file or shipped config name (default: paper)")
    p.add_argument("--out", required=True, help="output directory (replaced only when the run succeeds)")
    p.add_argument("--svg", action="store_true", help="also write SVG plots")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted design from the tuner's last completed round (its checkpoint next to --out)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="persistent JAX compilation cache (opt-in; also $QFTJAX_COMPILE_CACHE): a later process "
                        "with the same problem shapes skips most compilation")


def run(args) -> int:
    from optimize.compile_cache import enable
    enable(args.compile_cache)
    from experiments.design_study import run_design
    from sims.study import load_study

    cfg = load_study(args.config).problem       # the whole file is validated first
    out = Path(args.out)
    ckpt_dir = out.parent / f".{out.name}.design-checkpoint"
    if not args.resume and ckpt_dir.exists():
        shutil.rmtree(ckpt_dir)
    elif args.resume and (ckpt_dir / "tuner.pkl").is_file():
        print(f"resuming the tuning from {ckpt_dir / 'tuner.pkl'}")
    with atomic_output_dir(out) as tmp:
        design = run_design(cfg, tmp, svg=args.svg, progress=not args.no_progress,
                            checkpoint=ckpt_dir / "tuner.pkl" if cfg.tune is not None else None)
    shutil.rmtree(ckpt_dir, ignore_errors=True)
    verdict = "PASSED" if design["passed"] else "FAILED"
    print(f"{cfg.name}: verification {verdict}; results in {args.out}")
    return 0 if design["passed"] else 1
