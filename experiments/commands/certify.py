"""``qftjax certify``: Monte Carlo (ε, β) robustness certificate of a design on fresh samples.

The work is :func:`experiments.pipeline.certify.certify`; this module turns the arguments into
its :class:`~experiments.pipeline.certify.CertifyRequest`. Exit status 0 when certified, 1 when not.
"""
from __future__ import annotations

NAME = "certify"
COMPILE_CACHE = True     # the CLI adds --compile-cache DIR / --no-compile-cache (on by default)
HELP = "Monte Carlo robustness certificate (epsilon, beta) of a design on samples never used to tune it"


def add_arguments(p):
    p.add_argument("--config", default="paper", help="TOML file or shipped config name (default: paper)")
    p.add_argument("--out", required=True, help="output directory (re-running resumes from its chunks)")
    p.add_argument("--design", default=None, metavar="PATH",
                   help="design.json (or a directory holding one: a `qftjax design`/`run` output) or a tuning.json "
                        "to certify; default: the config's controller, tuned first when it has [design.tune]")
    p.add_argument("--n", type=int, default=None, help="samples (default: [certify] n_samples, or ln(1/b)/ln(1/(1-e)))")
    p.add_argument("--eps", type=float, default=None, help="violation probability epsilon (default 0.01)")
    p.add_argument("--beta", type=float, default=None, help="confidence 1 - beta (default beta = 1e-6)")
    p.add_argument("--seed", type=int, default=None, help="fresh-sample seed (default: [certify] seed)")
    p.add_argument("--chunk-size", type=int, default=None, help="samples per chunk (default: [certify] chunk_size)")
    p.add_argument("--executor", choices=("local", "ray"), default=None, help="where chunks run (default local)")
    p.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray)")
    p.add_argument("--no-worst-case", action="store_true", help="skip the adversarial worst-case search")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from experiments.pipeline.certify import CertifyOverrides, CertifyRequest, certify
    overrides = CertifyOverrides(n_samples=args.n, epsilon=args.eps, beta=args.beta, seed=args.seed,
                                 chunk_size=args.chunk_size, executor=args.executor, address=args.address)
    return certify(CertifyRequest(out=args.out, config=args.config, design=args.design, overrides=overrides,
                                  worst_case=not args.no_worst_case, progress=not args.no_progress)).exit_code
