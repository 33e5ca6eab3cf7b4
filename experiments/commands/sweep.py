"""``qftjax sweep``: tune a family of design problems and tabulate the results.

``--vary KEY=START:STOP:COUNT`` (repeatable; the family is the Cartesian product) sets a dotted
key of the config (``vehicle.iyy.range.1``, ``plant.parameters.k.range.1``, ``specs.0.weight``,
``design.tune.real_poles``;
list indices are integers) to ``COUNT`` values from START to STOP (linear; integers stay integers
when the key holds an integer). Every variant is tuned with the config's ``[design.tune]`` table
(or the paper structure K(s+z1)(s+z2)/s when it has none) and verified by the classical
verifier. All variants share one compiled solver (same structure and shapes: the problem data
are arguments of the jitted functions), each solving its multi-start batch in one vmapped call.
Writes ``sweep.csv``, ``sweep.json`` and one plot per figure (``<figure>.png``) against the
varied keys.

Interruption: each finished variant is checkpointed (``.<out>.sweep-checkpoint/``); after Ctrl-C
or SIGTERM, ``--resume`` reuses the finished variants (same variant config, same options) and
tunes the rest, giving the same final result as an uninterrupted run.
"""
from __future__ import annotations

import copy
import csv
import hashlib
import itertools
import json
import shutil
import time
from pathlib import Path

import numpy as np

from qftjax.errors import QFTInputError

from experiments.output import atomic_output_dir, provenance, write_json

NAME = "sweep"
HELP = "tune a family of QFT problems (--vary KEY=START:STOP:COUNT) and tabulate HF gain, crossover, margins, verdict"
FIGURES = ("hf_gain", "crossover_min_rad_s", "crossover_max_rad_s", "min_phase_margin_deg", "min_gain_margin_db")
DEFAULT_TUNE = {"integrators": 1, "real_zeros": 2}


def add_arguments(p):
    p.add_argument("--config", default="paper", help="TOML file or shipped config name (default: paper)")
    p.add_argument("--vary", action="append", required=True, metavar="KEY=START:STOP:COUNT",
                   help="config key and its values (repeatable; Cartesian product)")
    p.add_argument("--out", required=True, help="output directory (replaced only when the run succeeds)")
    p.add_argument("--n-starts", type=int, default=None, help="override design.tune.n_starts")
    p.add_argument("--resume", action="store_true",
                   help="reuse the variants finished by an interrupted run (its checkpoint next to --out)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="persistent JAX compilation cache (opt-in; also $QFTJAX_COMPILE_CACHE): a later process "
                        "with the same problem shapes skips most compilation")


def parse_vary(text: str) -> tuple[str, np.ndarray]:
    if "=" not in text:
        raise QFTInputError("--vary", text, "KEY=START:STOP:COUNT")
    key, rng = text.split("=", 1)
    parts = rng.split(":")
    if len(parts) != 3 or not key:
        raise QFTInputError("--vary", text, "KEY=START:STOP:COUNT")
    try:
        a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise QFTInputError("--vary", text, "START and STOP numbers, COUNT an integer") from None
    if n < 1 or n > 1000 or not (np.isfinite(a) and np.isfinite(b)):
        raise QFTInputError("--vary", text, "finite START/STOP and 1 <= COUNT <= 1000")
    return key, np.linspace(a, b, n)


def set_key(raw: dict, key: str, value):
    """Set dotted ``key`` in the raw config (must exist); ints stay ints."""
    node, parts = raw, key.split(".")
    for i, p in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, list):
            try:
                j = int(p)
                node[j]
            except (ValueError, IndexError):
                raise QFTInputError(f"--vary {key}", p, f"a list index 0..{len(node) - 1}") from None
            if last:
                node[j] = int(round(value)) if isinstance(node[j], int) and not isinstance(node[j], bool) else float(value)
            else:
                node = node[j]
        elif isinstance(node, dict):
            if p not in node:
                raise QFTInputError(f"--vary {key}", p, f"an existing key; here: {sorted(node)}")
            if last:
                old = node[p]
                if isinstance(old, (dict, list, str, bool)):
                    raise QFTInputError(f"--vary {key}", old, "the key must hold a number")
                node[p] = int(round(value)) if isinstance(old, int) else float(value)
            else:
                node = node[p]
        else:
            raise QFTInputError(f"--vary {key}", p, "a path through tables and lists")


def run(args) -> int:
    from optimize.compile_cache import enable
    enable(args.compile_cache)
    from qftjax.config import parse_toml, read_config_text
    from optimize.qft_tuner import options_from_config, tune
    from sims.study import STUDY_PRESETS, parse_study

    text, source = read_config_text(args.config, STUDY_PRESETS)
    try:
        base = parse_toml(text, source)
        study = parse_study(copy.deepcopy(base), text=text, source=source)   # the file as written
    except QFTInputError as exc:
        raise exc.in_file(source) from None
    varies = [parse_vary(v) for v in args.vary]
    if args.n_starts is not None and args.n_starts < 1:
        raise QFTInputError("--n-starts", args.n_starts, "an integer >= 1")
    base.setdefault("design", {}).setdefault("tune", dict(DEFAULT_TUNE))
    if args.n_starts is not None:
        base["design"]["tune"]["n_starts"] = int(args.n_starts)
    variants = []
    for combo in itertools.product(*[vals for _, vals in varies]):
        raw = copy.deepcopy(base)
        for (key, _), v in zip(varies, combo):
            set_key(raw, key, v)
        values = dict(zip([k for k, _ in varies], map(float, combo)))
        try:
            cfg = parse_study(raw, source=source).problem       # validate all first (the whole file)
        except QFTInputError as exc:
            label = ", ".join(f"{k}={v:g}" for k, v in values.items())
            raise QFTInputError(f"{exc.field} (variant {label})", exc.value, exc.allowed).in_file(source) from None
        key = hashlib.sha256(json.dumps(raw, sort_keys=True, default=str).encode()).hexdigest()
        variants.append((values, cfg, key))
    ckpt = Path(args.out).parent / f".{Path(args.out).name}.sweep-checkpoint"
    if not args.resume and ckpt.exists():
        shutil.rmtree(ckpt)
    rows, details = [], []
    t_all = time.perf_counter()
    for i, (values, cfg, key) in enumerate(variants):
        done = _checkpointed(ckpt, i, key) if args.resume else None
        if done is not None:
            rows.append(done["row"])
            details.append(done["detail"])
            continue
        structure, opts = options_from_config(cfg)
        res = tune(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, structure, opts, progress=not args.no_progress)
        v = res.verification or {}
        st = v.get("stability", {})
        disc = v.get("discrete")
        xo = st.get("crossover_rad_s", [None, None])
        row = {**values, "status": res.status, "passed": res.passed, "hf_gain": res.hf_gain,
               "crossover_min_rad_s": xo[0], "crossover_max_rad_s": xo[1],
               "min_phase_margin_deg": st.get("min_phase_margin_deg"), "min_gain_margin_db": st.get("min_gain_margin_db"),
               "passed_sampled_loop": None if disc is None else disc.get("passed"),
               "rounds": len(res.rounds), "wall_time_s": res.wall_time_s}
        rows.append(row)
        details.append({"variant": values, "result": res.to_json()})
        ckpt.mkdir(parents=True, exist_ok=True)
        write_json(ckpt / f"variant_{i:05d}.json", {"key": key, "row": row, "detail": details[-1]})
        done = _checkpointed(ckpt, i, key)          # the same JSON round trip as a resumed variant
        rows[-1], details[-1] = done["row"], done["detail"]
    with atomic_output_dir(Path(args.out)) as tmp:
        with open(tmp / "sweep.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        write_json(tmp / "sweep.json", {"config": source, "vary": [{"key": k, "values": v.tolist()} for k, v in varies],
                                        "rows": rows, "variants": details, "wall_time_s": time.perf_counter() - t_all,
                                        "note": "verdicts are the classical verifier's (qftjax.verify.verify)",
                                        "provenance": provenance(study)})
        _plots(tmp, rows, [k for k, _ in varies])
    shutil.rmtree(ckpt, ignore_errors=True)
    n_ok = sum(r["passed"] for r in rows)
    print(f"sweep: {n_ok}/{len(rows)} variants verified; results in {args.out}")
    return 0


def _checkpointed(ckpt: Path, i: int, key: str) -> dict | None:
    """The finished variant ``i`` of an interrupted run, if its config (``key``) is the same."""
    f = ckpt / f"variant_{i:05d}.json"
    if not f.is_file():
        return None
    try:
        data = json.loads(f.read_text())
    except (OSError, ValueError):
        return None
    return {"row": data["row"], "detail": data["detail"]} if data.get("key") == key else None


def _plots(out: Path, rows: list, keys: list):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    x = np.array([r[keys[0]] for r in rows]) if len(keys) == 1 else np.arange(len(rows))
    for fig_name in FIGURES:
        y = np.array([np.nan if r[fig_name] is None else r[fig_name] for r in rows], float)
        ok = np.array([r["passed"] for r in rows])
        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.plot(x, y, "-", color="0.6")
        ax.plot(x[ok], y[ok], "o", label="verified")
        ax.plot(x[~ok], y[~ok], "x", color="C3", label="not verified")
        ax.set_xlabel(keys[0] if len(keys) == 1 else "variant (" + " × ".join(keys) + ")")
        ax.set_ylabel(fig_name)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"{fig_name}.png", dpi=100)
        plt.close(fig)
