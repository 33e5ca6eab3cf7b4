"""``qftjax design``: templates, bounds, (tuning), verification, plots for one config.

The work is :func:`experiments.pipeline.design.design`; this module turns the arguments into its
:class:`~experiments.pipeline.design.DesignRequest` and prints the verdict (exit 1 when the
verifier fails the design).
"""
from __future__ import annotations

NAME = "design"
COMPILE_CACHE = True     # the CLI adds --compile-cache DIR / --no-compile-cache (on by default)
HELP = "QFT design of a config: templates, bounds, tuning (if asked), classical verification, plots"


def add_arguments(p):
    p.add_argument("--config", default="paper", help="TOML file or shipped config name (default: paper)")
    p.add_argument("--out", required=True, help="output directory (replaced only when the run succeeds)")
    p.add_argument("--svg", action="store_true", help="also write SVG plots")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted design from the tuner's last completed round (its checkpoint next to --out)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    from experiments.pipeline.design import DesignRequest, design
    outcome = design(DesignRequest(out=args.out, config=args.config, svg=bool(args.svg), resume=bool(args.resume),
                                   progress=not args.no_progress, compile_cache=args.compile_cache))
    print(f"{outcome.name}: verification {'PASSED' if outcome.passed else 'FAILED'}; results in {outcome.out}")
    return outcome.exit_code
