"""``qftjax retune``: re-design for a changed vehicle (or ArduPilot .param file), warm-started
from a previous run, verified, exported, diffed against the previous design.

Exit status: 0 when the new design passes the classical verifier, 1 when it fails it (every
output is still written, ``retune.json`` says ``"verified": false``), 2 for bad input (nothing
written). The work is :func:`experiments.pipeline.retune.retune` (helpers in
:mod:`experiments.retune`); this module turns the arguments into its request and prints the summary.
"""
from __future__ import annotations

NAME = "retune"
COMPILE_CACHE = True     # the CLI adds --compile-cache DIR / --no-compile-cache (on by default)
HELP = ("re-tune a previous run's design for a changed vehicle (--set KEY=VALUE) or ArduPilot .param file, "
        "warm-started; verify, export and diff against the previous design")


def add_arguments(p):
    p.add_argument("--from", dest="from_dir", required=True, metavar="RUN_DIR",
                   help="a qftjax run, design or retune output directory (its design and config are the start)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="change a config key (repeatable, applied in order): dotted path, list indices as "
                        "integers, VALUE a TOML value, e.g. vehicle.iyy=0.032, vehicle.mass.nominal=1.6, "
                        "vehicle.iyy.range=[0.026, 0.04], design.tune.n_starts=32")
    p.add_argument("--param-file", default=None, metavar="F.param",
                   help="ArduPilot .param file for the ArduCopter baseline ([arducopter] param_file)")
    p.add_argument("--out", required=True, help="output directory (replaced only when the run succeeds)")
    p.add_argument("--n-starts", type=int, default=None,
                   help="override design.tune.n_starts (the warm start is one of them)")
    p.add_argument("--keep-if-verified", action="store_true",
                   help="when the previous design already passes verification on the new problem, keep it "
                        "(no tuning; it is still verified and exported)")
    p.add_argument("--certify", action="store_true",
                   help="also run the Monte Carlo certificate of a verified design into OUT/certify")
    p.add_argument("--certify-n", type=int, default=None, metavar="N",
                   help="certificate samples (default: the config's [certify] n_samples)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    from experiments.pipeline.retune import RetuneRequest, retune, summary_lines
    outcome = retune(RetuneRequest(from_dir=args.from_dir, out=args.out, sets=tuple(args.sets),
                                   param_file=args.param_file, n_starts=args.n_starts,
                                   keep_if_verified=bool(args.keep_if_verified), certify=bool(args.certify),
                                   certify_n=args.certify_n, progress=not args.no_progress,
                                   compile_cache=args.compile_cache))
    for line in summary_lines(outcome.result, outcome.out):
        print(line)
    return outcome.exit_code
