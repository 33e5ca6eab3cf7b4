"""``qftjax sweep``: tune a family of design problems and tabulate the results.

``--vary KEY=START:STOP:COUNT`` (repeatable; the family is the Cartesian product) sets a dotted
key of the config (``vehicle.iyy.range.1``, ``plant.parameters.k.range.1``, ``specs.0.weight``,
``design.tune.real_poles``;
list indices are integers) to ``COUNT`` values from START to STOP (linear; integers stay integers
when the key holds an integer). Every variant is tuned with the config's ``[design.tune]`` table
(or the paper structure K(s+z1)(s+z2)/s when it has none) and verified by the classical
verifier.

Modes (``--mode``): ``auto`` (default) is ``vectorised`` on an accelerator backend and
``sequential`` on CPU, where the vmapped family solve is not faster than one variant after
another (each variant's solve already batches its starts; measured by the ``sweep_family``
benchmark, ``qftjax bench --only sweep_family``). ``vectorised`` tunes the variants of a chunk together
(:func:`optimize.family.tune_family`): each round's multi-start search of every variant that
shares the solver's shapes (structure, starts, template bucket, grids) is one family solve,
each solver step one jitted call of the kernels vmapped over variants × starts; the cheap
stages (prefilter fit, worst-case search, verification) run per variant. A variant alone with its shapes (e.g. a varied structure) is
tuned one by one, and its row says so (``mode``). ``sequential`` tunes one variant after
another (all sharing one compiled solver). Both run the same iterations per variant; the
designs agree bitwise on small families (tests) but the batched kernels may round differently,
which the multi-start search can turn into another local optimum (the benchmark reports the
largest HF-gain difference and whether the verdicts agree).

Chunks (``--chunk-size``, default 32) are fixed slices of the family; ``--executor ray``
(``--address``) runs each chunk as a Ray task (:mod:`sims.montecarlo.executors`), the same
computation as the local run. Writes ``sweep.csv``, ``sweep.json`` and one plot per figure
(``<figure>.png``) against the varied keys, and with two varied keys a heat map per figure
(``<figure>_heatmap.png``).

Interruption: each finished variant is checkpointed (``.<out>.sweep-checkpoint/``; locally as
soon as it finishes, with Ray when its chunk returns); after Ctrl-C or SIGTERM, ``--resume``
reuses the finished variants (same variant config, same options) and tunes the rest, giving
the same final result as an uninterrupted run. Each ``variant_<i>.json`` has a header
``variant_<i>.json.meta`` (:mod:`qftjax.integrity`: checksum, version, the variant config's
hash); one that fails its check is reported, moved aside and tuned again.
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
from qftjax.testhooks import pause_after_checkpoint

from experiments.output import atomic_output_dir, json_ready, provenance

NAME = "sweep"
COMPILE_CACHE = True     # the CLI adds --compile-cache DIR / --no-compile-cache (on by default)
HELP = "tune a family of QFT problems (--vary KEY=START:STOP:COUNT) and tabulate HF gain, crossover, margins, verdict"
FIGURES = ("hf_gain", "crossover_min_rad_s", "crossover_max_rad_s", "min_phase_margin_deg", "min_gain_margin_db")
DEFAULT_TUNE = {"integrators": 1, "real_zeros": 2}
MODES = ("auto", "vectorised", "sequential")
DEFAULT_CHUNK = 32      # fixed (not per executor): a chunk's members solve together, the same everywhere


def add_arguments(p):
    p.add_argument("--config", default="paper", help="TOML file or shipped config name (default: paper)")
    p.add_argument("--vary", action="append", required=True, metavar="KEY=START:STOP:COUNT",
                   help="config key and its values (repeatable; Cartesian product)")
    p.add_argument("--out", required=True, help="output directory (replaced only when the run succeeds)")
    p.add_argument("--n-starts", type=int, default=None, help="override design.tune.n_starts")
    p.add_argument("--resume", action="store_true",
                   help="reuse the variants finished by an interrupted run (its checkpoint next to --out)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--mode", choices=MODES, default="auto",
                   help="auto (default): vectorised on an accelerator, sequential on CPU (where the family solve "
                        "is not faster); vectorised: one family solve of the search stage for the variants of a "
                        "chunk that share the solver's shapes (the others one by one); sequential: one variant "
                        "after another")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="where the chunks run: this process (default) or one Ray task per chunk")
    p.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray)")
    p.add_argument("--chunk-size", type=int, default=None,
                   help=f"variants per chunk (one family solve; one Ray task; the unit of --resume for Ray runs; "
                        f"default {DEFAULT_CHUNK})")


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
    if args.chunk_size is not None and args.chunk_size < 1:
        raise QFTInputError("--chunk-size", args.chunk_size, "an integer >= 1")
    if args.address and args.executor != "ray":
        raise QFTInputError("--address", args.address, "only with --executor ray")
    if args.executor == "ray":
        from qftjax.optional import require_installed
        require_installed("ray", "--executor ray (the sweep's chunks as Ray tasks)")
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
            parse_study(raw, source=source)       # validate all first (the whole file)
        except QFTInputError as exc:
            label = ", ".join(f"{k}={v:g}" for k, v in values.items())
            raise QFTInputError(f"{exc.field} (variant {label})", exc.value, exc.allowed).in_file(source) from None
        key = hashlib.sha256(json.dumps(raw, sort_keys=True, default=str).encode()).hexdigest()
        variants.append((values, raw, key))
    n = len(variants)
    chunk = args.chunk_size or DEFAULT_CHUNK
    mode = resolve_mode(args.mode)
    ckpt = Path(args.out).parent / f".{Path(args.out).name}.sweep-checkpoint"
    if not args.resume and ckpt.exists():
        shutil.rmtree(ckpt)
    t_all = time.perf_counter()
    # finished variants: only their rows stay in memory (the details are read back from the
    # checkpoints one at a time when sweep.json is written), so memory stays flat over the family
    done = {i: d["row"] for i, (_, _, key) in enumerate(variants)
            if args.resume and (d := _checkpointed(ckpt, i, key)) is not None}
    todo = tuple((i, values, raw) for i, (values, raw, _) in enumerate(variants) if i not in done)
    # fixed chunks [a, b) of the family (the same for every executor and on resume)
    ranges = [(a, min(a + chunk, n)) for a in range(0, n, chunk) if any(a <= i < a + chunk for i, _, _ in todo)]

    def finish(i: int, row: dict, detail: dict):
        from qftjax import integrity
        text = json.dumps(json_ready({"key": variants[i][2], "row": row, "detail": detail}), indent=2) + "\n"
        integrity.write_record(ckpt / f"variant_{i:05d}.json", text.encode(), kind="sweep",
                               config_hash=variants[i][2], sidecar=True)
        back = _checkpointed(ckpt, i, variants[i][2])      # the same JSON round trip as a resumed variant
        if back is None:
            raise QFTInputError("sweep checkpoint", str(ckpt / f"variant_{i:05d}.json"),
                                "a checkpoint that reads back as written (it was damaged just after writing)")
        done[i] = back["row"]
        pause_after_checkpoint("sweep")

    if todo:
        import qftjax
        from sims.montecarlo.executors import run_tasks
        local = args.executor != "ray"
        task = SweepTask(source, tuple((i, values, raw, i not in done) for i, (values, raw, _) in enumerate(variants)),
                         mode, progress=local and not args.no_progress, on_done=finish if local else None)
        for _, _, out in run_tasks(task, ranges, args.executor or "local", args.address, setup=qftjax.enable_x64):
            for i, row, detail in out["variants"]:
                if i not in done:
                    finish(i, row, detail)
    rows = [done[i] for i in range(n)]
    modes = {m: sum(r.get("mode") == m for r in rows) for m in ("vectorised", "sequential")}
    mode_note = {"requested": args.mode, "resolved": mode, "backend": _backend(), "executor": args.executor or "local", "chunk_size": chunk,
                 "n_vectorised": modes["vectorised"], "n_sequential": modes["sequential"],
                 "note": ("vectorised: the search stage of every variant of a chunk sharing the solver's shapes "
                          "runs in one family solve (optimize.family); variants alone with their shapes are tuned "
                          "one by one. A variant's wall_time_s counts from the start of its chunk.")}
    with atomic_output_dir(Path(args.out)) as tmp:
        with open(tmp / "sweep.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        _write_sweep_json(tmp / "sweep.json",
                          {"config": source, "vary": [{"key": k, "values": v.tolist()} for k, v in varies],
                           "mode": mode_note, "rows": rows, "variants": _VARIANTS,
                           "wall_time_s": time.perf_counter() - t_all,
                           "note": "verdicts are the classical verifier's (qftjax.verify.verify)",
                           "provenance": provenance(study)},
                          (_detail(ckpt, i, variants[i][2]) for i in range(n)))
        _plots(tmp, rows, [k for k, _ in varies], [vals for _, vals in varies])
    shutil.rmtree(ckpt, ignore_errors=True)
    n_ok = sum(r["passed"] for r in rows)
    how = (f"{modes['vectorised']} vectorised, {modes['sequential']} one by one"
           + (" (alone with their problem shapes in their chunk)" if mode == "vectorised"
              and modes["sequential"] else ""))
    print(f"sweep: {n_ok}/{len(rows)} variants verified ({how}); results in {args.out}")
    return 0


def _backend() -> str:
    import jax
    return jax.default_backend()


def resolve_mode(mode: str) -> str:
    """``auto`` -> ``vectorised`` on an accelerator backend (GPU/TPU), ``sequential`` on CPU."""
    if mode not in MODES:
        raise QFTInputError("--mode", mode, f"one of {list(MODES)}")
    if mode != "auto":
        return mode
    return "sequential" if _backend() == "cpu" else "vectorised"


def _row(values: dict, res, mode: str) -> dict:
    v = res.verification or {}
    st = v.get("stability", {})
    disc = v.get("discrete")
    xo = st.get("crossover_rad_s", [None, None])
    return {**values, "status": res.status, "passed": res.passed, "hf_gain": res.hf_gain,
            "crossover_min_rad_s": xo[0], "crossover_max_rad_s": xo[1],
            "min_phase_margin_deg": st.get("min_phase_margin_deg"), "min_gain_margin_db": st.get("min_gain_margin_db"),
            "passed_sampled_loop": None if disc is None else disc.get("passed"),
            "rounds": len(res.rounds), "mode": mode, "wall_time_s": res.wall_time_s}


class SweepTask:
    """One chunk of the family: ``task(a, b)`` tunes the pending variants with index in [a, b)
    (``variants``: (index, values, raw config, pending) per variant) and returns
    ``{"variants": [(index, row, detail), ...]}``. Picklable (a Ray task); ``on_done(i, row,
    detail)`` (local runs only) checkpoints each variant as soon as it is finished. The chunk's
    finished variants (resume) only take part in choosing the modes, so a variant's mode does
    not depend on where a run was interrupted."""

    def __init__(self, source: str, variants: tuple, mode: str, progress: bool = False, on_done=None):
        self.source, self.variants, self.mode, self.progress, self.on_done = source, variants, mode, progress, on_done

    def __getstate__(self):
        return {**self.__dict__, "on_done": None}

    def __call__(self, a: int, b: int) -> dict:
        from optimize.family import FamilyMember, plan_modes, tune_family
        from optimize.qft_tuner import options_from_config, tune
        from sims.study import parse_study

        chunk = [v for v in self.variants if a <= v[0] < b]
        pending = [k for k, v in enumerate(chunk) if v[3]]
        out = []

        def done(k, res, mode):
            i, values = chunk[pending[k]][:2]
            item = (i, _row(values, res, mode), {"variant": values, "result": res.to_json()})
            out.append(item)
            if self.on_done is not None:
                self.on_done(*item)
        cfgs = [parse_study(copy.deepcopy(v[2]), source=self.source).problem for v in chunk]
        if self.mode == "sequential":
            for k, j in enumerate(pending):
                cfg = cfgs[j]
                structure, opts = options_from_config(cfg)
                done(k, tune(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, structure, opts,
                             progress=self.progress), "sequential")
        else:
            members = []
            for cfg in cfgs:
                structure, opts = options_from_config(cfg)
                members.append(FamilyMember(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, structure, opts))
            modes = plan_modes(members) if len(pending) < len(chunk) else None
            todo = [members[j] for j in pending]
            tune_family(todo, progress=self.progress, modes=None if modes is None else [modes[j] for j in pending],
                        on_done=lambda k, res: done(k, res, todo[k].mode))
        return {"variants": sorted(out, key=lambda t: t[0])}


_VARIANTS = "\x00sweep-variants\x00"     # where _write_sweep_json puts the variants' details


def _detail(ckpt: Path, i: int, key: str) -> dict:
    d = _checkpointed(ckpt, i, key)
    if d is None:
        raise QFTInputError("sweep checkpoint", str(ckpt / f"variant_{i:05d}.json"),
                            "the finished variant's checkpoint, intact until sweep.json is written "
                            "(re-run with --resume: the variant is tuned again)")
    return d["detail"]


def _write_sweep_json(path: Path, data: dict, details) -> None:
    """:func:`experiments.output.write_json` of ``data`` with its ``"variants"`` (the placeholder
    :data:`_VARIANTS`) written one detail at a time from ``details``: the same text, with one
    variant's detail in memory at a time."""
    import os

    from experiments.output import kill_point
    head, tail = json.dumps(json_ready(data), indent=2).split(json.dumps(_VARIANTS), 1)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w") as fh:
            fh.write(head + "[")
            for k, d in enumerate(details):
                item = json.dumps(json_ready(d), indent=2).replace("\n", "\n    ")
                fh.write(("," if k else "") + "\n    " + item)
            fh.write("\n  ]" + tail + "\n")
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    kill_point("json-tmp", path)
    os.replace(tmp, path)


def _checkpointed(ckpt: Path, i: int, key: str) -> dict | None:
    """The finished variant ``i`` of an interrupted run, if its config (``key``) is the same."""
    from qftjax import integrity
    payload = integrity.load_valid(ckpt / f"variant_{i:05d}.json", kind="sweep", config_hash=key, sidecar=True,
                                   what="sweep variant", action="tuning it again")
    if payload is None:
        return None
    try:
        data = json.loads(payload)
        return {"row": data["row"], "detail": data["detail"]} if data.get("key") == key else None
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        integrity.discard(integrity.InvalidRecord(ckpt / f"variant_{i:05d}.json", "unparsable",
                                                  f"unreadable variant ({exc!r})"), "sweep variant",
                          "tuning it again")
        return None


def _plots(out: Path, rows: list, keys: list, values: list | None = None):
    """One plot per figure against the varied key (against the variant index for several keys),
    and with exactly two varied keys a heat map per figure (``<figure>_heatmap.png``: first key
    on x, second on y; unverified variants crossed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    x = np.array([r[keys[0]] for r in rows]) if len(keys) == 1 else np.arange(len(rows))
    ok = np.array([bool(r["passed"]) for r in rows])
    for fig_name in FIGURES:
        y = np.array([np.nan if r[fig_name] is None else r[fig_name] for r in rows], float)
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
    if len(keys) != 2:
        return
    xs, ys = (np.asarray(v, float) for v in (values or [sorted({r[k] for r in rows}) for k in keys]))
    for fig_name in FIGURES:
        Z = np.full((len(ys), len(xs)), np.nan)
        bad = np.zeros_like(Z, bool)
        for r, good in zip(rows, ok):   # rows: Cartesian product, first key outer
            i, j = int(np.argmin(np.abs(ys - r[keys[1]]))), int(np.argmin(np.abs(xs - r[keys[0]])))
            Z[i, j] = np.nan if r[fig_name] is None else r[fig_name]
            bad[i, j] = not good
        fig, ax = plt.subplots(figsize=(5.2, 3.8))
        ex = _edges(xs), _edges(ys)
        m = ax.pcolormesh(ex[0], ex[1], np.ma.masked_invalid(Z), shading="flat", cmap="viridis")
        fig.colorbar(m, ax=ax, label=fig_name)
        if bad.any():
            jj, ii = np.meshgrid(np.arange(len(xs)), np.arange(len(ys)))
            ax.plot(xs[jj[bad]], ys[ii[bad]], "x", color="C3", ms=9, mew=2, label="not verified")
            ax.legend(fontsize=7, loc="upper right")
        ax.set_xlabel(keys[0])
        ax.set_ylabel(keys[1])
        fig.tight_layout()
        fig.savefig(out / f"{fig_name}_heatmap.png", dpi=100)
        plt.close(fig)


def _edges(v: np.ndarray) -> np.ndarray:
    """Cell edges around the (sorted) centres ``v``."""
    if len(v) == 1:
        d = abs(v[0]) * 0.05 or 0.5
        return np.array([v[0] - d, v[0] + d])
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[2 * v[0] - mid[0]], mid, [2 * v[-1] - mid[-1]]])
