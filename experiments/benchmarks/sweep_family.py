"""Benchmark: a family of QFT design problems tuned by the vectorised family solver
(:func:`optimize.family.tune_family`: one family solve of every round's multi-start search)
vs one-by-one tuning (:func:`optimize.qft_tuner.tune` per member), measured in the same run.

The family: the paper's pitch loop (``paper`` config, its ``[design.tune]``) for a vehicle mass
from 1.2 to 2.4 kg. The mass itself does not enter the attitude plant
P(s) = 1/(I·s²·(τ_m·s + 1)) (``sims.vehicle.axis_model``), so each member scales the pitch
(and roll, tied) inertia with the mass, I ∝ m at fixed geometry: ``vehicle.iyy``/``vehicle.ixx``
nominal and range are the config's times m / 1.5 kg (the config's nominal mass). 64 members in
full mode with the config's 16 starts and 2 worst-case rounds (``--max-rounds``; the config has
4), 3 in quick mode with 4 starts and one round, unless ``--n-starts`` / ``--max-rounds`` say
otherwise. The vectorised method solves chunks of ``qftjax sweep``'s default size
(:data:`experiments.commands.sweep.DEFAULT_CHUNK`) unless ``--chunk-size`` says otherwise.

Each method runs in a fresh Python process (so "cold" includes every compilation: solver,
worst-case search, verifier), then again in the same process ("warm"). Reported: wall times,
the speed-up (one by one / vectorised), and the equal-accuracy check (max relative HF-gain
difference between the two methods' designs, verdict and status agreement). Load averages
are recorded with every timing (the machine may be shared), and each process's peak resident
memory (a long in-process sweep once ran out of memory: every member compiled new functions).
"""
from __future__ import annotations

import copy
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

NAME = "sweep_family"
MASS_KG = (1.2, 2.4)
NOMINAL_MASS_KG = 1.5


def _load():
    return [round(x, 2) for x in os.getloadavg()]


def family(n_members: int, n_starts: int | None = None, max_rounds: int | None = None,
           config: str = "paper") -> tuple[list, list]:
    """(masses, optimize.family.FamilyMember per mass) of the benchmark family."""
    from qftjax.config import parse_toml, read_config_text
    from sims.study import STUDY_PRESETS, parse_study
    from experiments.commands.sweep import set_key
    from optimize.family import FamilyMember
    from optimize.qft_tuner import options_from_config

    text, source = read_config_text(config, STUDY_PRESETS)
    base = parse_toml(text, source)
    tune = base["design"]["tune"]
    if n_starts is not None:
        tune["n_starts"] = int(n_starts)
    if max_rounds is not None:
        tune["max_rounds"] = int(max_rounds)
    masses = np.linspace(*MASS_KG, n_members)
    members = []
    for m in masses:
        raw = copy.deepcopy(base)
        scale = m / NOMINAL_MASS_KG
        for axis in ("iyy", "ixx"):
            v = base["vehicle"][axis]
            for key, val in (("nominal", v["nominal"]), ("range.0", v["range"][0]), ("range.1", v["range"][1])):
                set_key(raw, f"vehicle.{axis}.{key}", val * scale)
        cfg = parse_study(raw, source=source).problem
        s, o = options_from_config(cfg)
        members.append(FamilyMember(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, s, o))
    return masses.tolist(), members


def _summary(results) -> list:
    return [{"hf_gain": r.hf_gain, "passed": bool(r.passed), "status": r.status, "rounds": len(r.rounds),
             "family_mode": getattr(r, "family_mode", None)} for r in results]


def _one(method: str, n_members: int, n_starts, max_rounds, chunk: int | None) -> dict:
    """Cold then warm run of one method in this (fresh) process."""
    import qftjax
    qftjax.enable_x64()
    from optimize.family import tune_family
    from optimize.qft_tuner import tune

    masses, members = family(n_members, n_starts, max_rounds)
    out = {"method": method, "n_members": n_members, "n_starts": members[0].options.n_starts,
           "max_rounds": members[0].options.max_rounds}
    for phase in ("cold", "warm"):
        l0 = _load()
        t0 = time.perf_counter()
        if method == "sequential":
            res = [tune(m.plant, m.specs, m.design_omegas, m.structure, m.options, progress=False) for m in members]
        else:
            c = chunk or len(members)
            res = []
            for a in range(0, len(members), c):
                res += tune_family(members[a:a + c], progress=False)
        wall = time.perf_counter() - t0
        out[phase] = {"wall_time_s": wall, "load_before": l0, "load_after": _load(),
                      "search_time_s": float(sum(r.search_time_s for r in res)) if method == "sequential" else None,
                      "results": _summary(res)}
    out["masses_kg"] = masses
    out["chunk_size"] = None if method == "sequential" else (chunk or len(members))
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def _sub(method: str, n_members: int, n_starts, max_rounds, chunk) -> dict:
    cmd = [sys.executable, "-m", "experiments.benchmarks.sweep_family", "--one", method, "--members", str(n_members)]
    for flag, v in (("--n-starts", n_starts), ("--max-rounds", max_rounds), ("--chunk-size", chunk)):
        if v is not None:
            cmd += [flag, str(v)]
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=root)
    if p.returncode != 0:
        return {"method": method, "error": p.stderr[-3000:]}
    return json.loads(p.stdout.strip().splitlines()[-1])


def compare(seq: dict, vec: dict) -> dict:
    """Speed-up and equal-accuracy check of the two methods' runs."""
    out = {}
    for phase in ("cold", "warm"):
        out[f"speedup_{phase}"] = seq[phase]["wall_time_s"] / vec[phase]["wall_time_s"]
    a, b = seq["warm"]["results"], vec["warm"]["results"]
    rel = [abs(y["hf_gain"] - x["hf_gain"]) / abs(x["hf_gain"]) for x, y in zip(a, b)]
    out["max_rel_hf_gain_diff"] = float(max(rel))
    # the designs that count: members both methods verified (an unverified member's HF gain is its
    # least-violating point, not a design)
    both = [r for r, x, y in zip(rel, a, b) if x["passed"] and y["passed"]]
    out["max_rel_hf_gain_diff_verified"] = float(max(both)) if both else None
    out["verdicts_agree"] = all(x["passed"] == y["passed"] for x, y in zip(a, b))
    out["statuses_agree"] = all(x["status"] == y["status"] for x, y in zip(a, b))
    out["n_verified"] = {"sequential": sum(x["passed"] for x in a), "vectorised": sum(y["passed"] for y in b)}
    out["n_vectorised_members"] = sum(y["family_mode"] == "vectorised" for y in b)
    out["cold_equals_warm"] = (seq["cold"]["results"] == seq["warm"]["results"]
                               and vec["cold"]["results"] == vec["warm"]["results"])
    return out


def run(quick: bool = False, n_members: int | None = None, n_starts: int | None = None,
        max_rounds: int | None = None, chunk: int | None = None) -> dict:
    if quick:
        n_members = n_members or 3
    n_members, n_starts, max_rounds = n_members or 64, n_starts or (4 if quick else 16), max_rounds or (1 if quick else 2)
    if chunk is None:
        from experiments.commands.sweep import DEFAULT_CHUNK
        chunk = DEFAULT_CHUNK
    seq = _sub("sequential", n_members, n_starts, max_rounds, None)
    vec = _sub("vectorised", n_members, n_starts, max_rounds, chunk)
    res = {"name": NAME, "quick": quick, "family": {
        "config": "paper", "mass_kg": list(MASS_KG), "n_members": n_members,
        "varied": "vehicle.iyy and vehicle.ixx (nominal and range) x m/1.5 kg: the mass does not enter the "
                  "attitude plant 1/(I s^2 (tau_m s + 1)); the inertia scales with the mass at fixed geometry"},
        "sequential": seq, "vectorised": vec, "cpu_count": os.cpu_count()}
    if "error" in seq or "error" in vec:
        res["summary"] = "error: " + (seq.get("error") or vec.get("error"))[-300:]
        return res
    c = compare(seq, vec)
    res["comparison"] = c
    res["summary"] = (f"{n_members} members, {seq['n_starts']} starts: one by one {seq['warm']['wall_time_s']:.1f} s "
                      f"warm ({seq['cold']['wall_time_s']:.1f} s cold), vectorised {vec['warm']['wall_time_s']:.1f} s "
                      f"warm ({vec['cold']['wall_time_s']:.1f} s cold): x{c['speedup_warm']:.2f} warm, "
                      f"x{c['speedup_cold']:.2f} cold; max rel HF-gain diff {c['max_rel_hf_gain_diff']:.2g} "
                      f"({c['max_rel_hf_gain_diff_verified'] or 0:.2g} over the verified designs), "
                      f"verdicts agree: {c['verdicts_agree']}; peak memory {seq['peak_rss_mib']:.0f} / "
                      f"{vec['peak_rss_mib']:.0f} MiB")
    res["note"] = ("wall times of the whole tuning of every member (rounds, prefilter, worst-case search, "
                   "verifier); cold = first run in a fresh process (every compilation), warm = the same run "
                   "again in that process. Timings on a shared machine: see the load averages.")
    return res


if __name__ == "__main__":
    def _arg(flag, typ=int):
        return typ(sys.argv[sys.argv.index(flag) + 1]) if flag in sys.argv else None
    kw = dict(n_members=_arg("--members"), n_starts=_arg("--n-starts"), max_rounds=_arg("--max-rounds"),
              chunk=_arg("--chunk-size"))
    if "--one" in sys.argv:
        print(json.dumps(_one(_arg("--one", str), kw["n_members"], kw["n_starts"], kw["max_rounds"], kw["chunk"]),
                         default=float))
    else:
        print(json.dumps(run(quick="--quick" in sys.argv, **kw), indent=1, default=float))
