"""``qftjax run``: the whole study on one config, stage by stage, resumable.

Stages: design → verify → tune (joint, through the simulator) → simulate the paper's four
experiments → certify → report; each kept when complete with the same inputs, so a re-run
resumes where it stopped. The work is :func:`experiments.pipeline.run.run_study`; this module
turns the arguments into its :class:`~experiments.pipeline.run.RunRequest` and prints the verdict.
"""
from __future__ import annotations

NAME = "run"
COMPILE_CACHE = True     # the CLI adds --compile-cache DIR / --no-compile-cache (on by default)
HELP = ("run the whole study on a config (default: the shipped paper config): design, verify, tune, "
        "simulate, certify, report; resumable by stage")


def add_arguments(p):
    p.add_argument("--config", default="paper", help="TOML file or shipped config name (default: paper)")
    p.add_argument("--out", default="runs/default", help="output directory (default runs/default)")
    p.add_argument("--quick", action="store_true",
                   help="small sample counts: the whole study in a few minutes (a smoke run, not a result)")
    p.add_argument("--seed", type=int, default=None,
                   help="base seed: design/verification N, scenarios N, tuning N+1000/2000/3000, certify N+4000")
    p.add_argument("--force", action="store_true", help="recompute every stage")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    from experiments.pipeline.run import RunRequest, run_study
    outcome = run_study(RunRequest(config=args.config, out=args.out, quick=bool(args.quick), seed=args.seed,
                                   force=bool(args.force), progress=not args.no_progress,
                                   compile_cache=args.compile_cache))
    print(f"run complete: {outcome.verdict}; summary {outcome.summary}"
          + (f", report {outcome.report}" if outcome.report is not None else ""))
    return outcome.exit_code
