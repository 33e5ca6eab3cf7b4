"""``qftjax bench``: run the benchmarks in :mod:`experiments.benchmarks`, write JSON."""
from __future__ import annotations

import importlib
import pkgutil
import time
from pathlib import Path

import experiments.benchmarks as _bench
from qftjax.errors import QFTInputError

from experiments.output import write_json

NAME = "bench"
HELP = "run benchmarks (each against a baseline measured in the same run) and write JSON"
# --out is a shared folder of one <name>.json per benchmark (each written atomically): two bench
# processes may write different benchmarks to it at once, so it is not locked
LOCK_OUT = False


def available() -> dict:
    mods = {}
    for info in sorted(pkgutil.iter_modules(_bench.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"experiments.benchmarks.{info.name}")
        if hasattr(mod, "NAME") and hasattr(mod, "run"):
            mods[mod.NAME] = mod
    return mods


def add_arguments(p):
    p.add_argument("--only", action="append", default=None, help="run only this benchmark (repeatable)")
    p.add_argument("--quick", action="store_true", help="smaller sizes (smoke run)")
    p.add_argument("--out", default="runs/bench", help="directory for <name>.json (default runs/bench)")
    p.add_argument("--list", action="store_true", help="list the benchmarks and exit")


def run(args) -> int:
    mods = available()
    if args.list:
        for n, m in mods.items():
            print(f"{n}: {(m.__doc__ or '').strip().splitlines()[0] if m.__doc__ else ''}")
        return 0
    names = args.only or list(mods)
    for n in names:
        if n not in mods:
            raise QFTInputError("--only", n, f"known benchmarks: {sorted(mods)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import os

    from optimize.compile_cache import ENV
    before = os.environ.get(ENV)
    os.environ[ENV] = "off"      # compile times are cold ones (also in the subprocesses benchmarks start)
    try:
        for n in names:
            t0 = time.perf_counter()
            res = mods[n].run(quick=args.quick)
            res = {"benchmark": n, "quick": bool(args.quick), "total_wall_s": time.perf_counter() - t0, **res}
            tmp = out / f".{n}.json.tmp"
            write_json(tmp, res)
            tmp.replace(out / f"{n}.json")
            print(f"{n}: {res.get('summary', '')} -> {out / (n + '.json')}")
    finally:
        if before is None:
            os.environ.pop(ENV, None)
        else:
            os.environ[ENV] = before
    return 0
