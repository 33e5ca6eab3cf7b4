"""``qftjax simulate``: fly one scenario with both controller stacks, write summary.json and plots.

    qftjax simulate --config FILE --scenario step|disturbance|square|hover --out DIR
                    [--n-plants N] [--n-wind W] [--seed S]

The work, and the outputs it writes (``summary.json``, ``tables.json``/``tables.csv`` in the
paper's layout, PNG plots per case, the square's Monte Carlo files), are
:mod:`experiments.pipeline.scenarios`; this module turns the arguments into its
:class:`~experiments.pipeline.scenarios.SimulateRequest` and prints the headline per case.
"""
from __future__ import annotations

NAME = "simulate"
COMPILE_CACHE = True     # the CLI adds --compile-cache DIR / --no-compile-cache (on by default)
HELP = "fly a scenario (step, disturbance, square, hover) with the QFT-fuzzy and ArduCopter stacks"


def add_arguments(p):
    p.add_argument("--config", default="paper", help="TOML file or shipped config name (default: paper)")
    p.add_argument("--scenario", required=True, help="step | disturbance | square | hover")
    p.add_argument("--out", required=True, help="output directory (replaced atomically)")
    p.add_argument("--n-plants", type=int, default=None, help="plants sampled from the vehicle box")
    p.add_argument("--n-wind", type=int, default=None, help="wind cases per plant")
    p.add_argument("--seed", type=int, default=None, help="sampling seed")


def run(args) -> int:
    from experiments.pipeline.scenarios import SimulateRequest, simulate, summary_lines
    summary = simulate(SimulateRequest(scenario=args.scenario, out=args.out, config=args.config,
                                       n_plants=args.n_plants, n_wind=args.n_wind, seed=args.seed))
    for line in summary_lines(summary):
        print(line)
    print(f"wrote {args.out}")
    return 0
