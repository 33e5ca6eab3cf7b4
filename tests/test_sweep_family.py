"""Vectorised family tuning (optimize.family) and the sweep's modes, executors and heat maps:
the family solve gives the one-by-one tuner's verified designs; variants with other shapes fall
back to one by one; a local Ray run equals the local run."""
import copy
import json
from pathlib import Path

import numpy as np
import pytest

from _plots import assert_png_drawn

HF_RTOL = 1e-6       # same designs up to solver round-off (observed: bitwise equal on CPU)


def _members(ks, n_starts=2, **tune_over):
    from qftjax.config import parse_toml, read_config_text
    from sims.study import STUDY_PRESETS, parse_study
    from experiments.commands.sweep import set_key
    from optimize.family import FamilyMember
    from optimize.qft_tuner import options_from_config

    text, source = read_config_text("textbook_integrator", STUDY_PRESETS)
    base = parse_toml(text, source)
    base["design"]["tune"].update(n_starts=n_starts, **tune_over)
    out = []
    for k in ks:
        raw = copy.deepcopy(base)
        set_key(raw, "plant.parameters.k.range.1", k)
        cfg = parse_study(raw, source=source).problem
        s, o = options_from_config(cfg)
        out.append(FamilyMember(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, s, o))
    return out


def test_family_solve_equals_one_by_one():
    """Two variants: one family solve per round vs tune() each; HF gains within HF_RTOL, same
    verdicts, statuses, rounds and per-round solver iteration counts (per-member early stops)."""
    from optimize.family import tune_family
    from optimize.qft_tuner import tune

    ms = _members([8.0, 10.0])
    seq = [tune(m.plant, m.specs, m.design_omegas, m.structure, m.options, progress=False) for m in ms]
    done = []
    fam = tune_family(ms, progress=False, on_done=lambda i, r: done.append(i))
    assert sorted(done) == [0, 1]
    for a, b, m in zip(seq, fam, ms):
        assert m.mode == "vectorised" and b.family_mode == "vectorised"
        assert a.passed == b.passed and a.status == b.status
        np.testing.assert_allclose(b.hf_gain, a.hf_gain, rtol=HF_RTOL)
        np.testing.assert_allclose(b.theta, a.theta, rtol=1e-5, atol=1e-8)
        assert len(a.rounds) == len(b.rounds)
        for ra, rb in zip(a.rounds, b.rounds):
            assert ra["solver"]["outer_iterations"] == rb["solver"]["outer_iterations"]
            assert ra["solver"]["lbfgs_steps"] == rb["solver"]["lbfgs_steps"]
            assert ra["n_feasible_starts"] == rb["n_feasible_starts"]


def test_family_solver_matches_solver_per_member():
    """The family solver alone on a toy problem: member v's result is solve(theta0[v], data[v])."""
    import jax.numpy as jnp
    from optimize.family import make_family_solver
    from optimize.solver import SolverOptions, make_solver

    opts = SolverOptions(n_outer=4, n_inner=10, lbfgs_steps=10, n_feasibility=5)
    objective = lambda th: jnp.sum(th ** 2)                          # noqa: E731
    constraints = lambda th, d: jnp.stack([th[0] - d["a"], d["b"] - th[1]])   # th0 >= a, th1 <= b
    rng = np.random.default_rng(0)
    V, B = 3, 4
    th0 = rng.normal(size=(V, B, 2))
    data = {"a": jnp.asarray([0.5, 1.0, 2.0]), "b": jnp.asarray([-1.0, -0.5, 0.0])}
    lo, hi = np.full((V, 2), -5.0), np.full((V, 2), 5.0)
    req = np.zeros((V, 2))
    solve, _ = make_solver(objective, constraints, opts)
    for batching in ("vmap",):
        fsolve, _ = make_family_solver(objective, constraints, opts, batching)
        th, f, c, stats = fsolve(th0, data, lo, hi, req)
        for v in range(V):
            t1, f1, c1, s1 = solve(th0[v], {"a": data["a"][v], "b": data["b"][v]}, bounds=(lo[v], hi[v]),
                                   required=req[v])
            np.testing.assert_allclose(th[v], t1, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(f[v], f1, rtol=1e-9, atol=1e-12)
            assert stats[v] == s1


def test_members_with_other_shapes_fall_back_to_one_by_one():
    """A member whose search has other shapes (here: another number of starts) is tuned alone,
    with tune()'s own solver, and is labelled so."""
    from optimize.family import tune_family
    from optimize.qft_tuner import tune

    ms = _members([8.0], n_starts=2, max_rounds=1) + _members([9.0], n_starts=3, max_rounds=1)
    fam = tune_family(ms, progress=False)
    assert [m.mode for m in ms] == ["sequential", "sequential"]
    a = tune(ms[1].plant, ms[1].specs, ms[1].design_omegas, ms[1].structure, ms[1].options, progress=False)
    assert fam[1].hf_gain == a.hf_gain and fam[1].passed == a.passed


def test_sweep_cli_bad_mode_options(tmp_path):
    from experiments.cli import main
    base = ["sweep", "--config", "textbook_integrator", "--vary", "plant.parameters.k.range.1=8:10:2",
            "--out", str(tmp_path / "o")]
    assert main(base + ["--chunk-size", "0"]) == 2
    assert main(base + ["--address", "1.2.3.4:6379"]) == 2          # --address needs --executor ray
    assert not (tmp_path / "o").exists()


def _rows(path):
    data = json.loads((path / "sweep.json").read_text())
    return data, [{k: v for k, v in r.items() if k not in ("wall_time_s", "mode")} for r in data["rows"]]


@pytest.mark.slow
def test_sweep_vectorised_equals_sequential_and_heatmaps(tmp_path):
    """Two varied keys (2 x 2 family): vectorised and sequential sweeps give the same table; the
    heat maps are written."""
    from experiments.cli import main
    argv = ["sweep", "--config", "textbook_integrator", "--vary", "plant.parameters.k.range.1=8:10:2",
            "--vary", "plant.parameters.a.range.1=9:10:2", "--n-starts", "2", "--no-progress"]
    assert main(argv + ["--out", str(tmp_path / "v"), "--mode", "vectorised"]) == 0
    assert main(argv + ["--out", str(tmp_path / "s"), "--mode", "sequential"]) == 0
    dv, rv = _rows(tmp_path / "v")
    ds, rs = _rows(tmp_path / "s")
    assert [r["mode"] for r in dv["rows"]] == ["vectorised"] * 4 and dv["mode"]["n_vectorised"] == 4
    assert [r["mode"] for r in ds["rows"]] == ["sequential"] * 4
    for a, b in zip(rv, rs):
        assert a["passed"] == b["passed"] and a["status"] == b["status"]
        np.testing.assert_allclose(a["hf_gain"], b["hf_gain"], rtol=HF_RTOL)
    for fig in ("hf_gain", "crossover_min_rad_s", "min_phase_margin_deg"):
        assert_png_drawn(tmp_path / "v" / f"{fig}.png")
        assert_png_drawn(tmp_path / "v" / f"{fig}_heatmap.png")


@pytest.mark.slow
def test_sweep_ray_equals_local(tmp_path):
    """A local Ray with 2 CPUs; chunks [0, 2) (one family solve) and [2, 3) (one variant, one by
    one): the same table and designs as the local run with the same chunks."""
    pytest.importorskip("ray")
    import ray
    from experiments.cli import main
    argv = ["sweep", "--config", "textbook_integrator", "--vary", "plant.parameters.k.range.1=8:10:3",
            "--n-starts", "2", "--no-progress", "--chunk-size", "2", "--mode", "vectorised"]
    assert main(argv + ["--out", str(tmp_path / "local")]) == 0
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        assert main(argv + ["--out", str(tmp_path / "ray"), "--executor", "ray"]) == 0
    finally:
        ray.shutdown()
    dl, rl = _rows(tmp_path / "local")
    dr, rr = _rows(tmp_path / "ray")
    # a Ray worker is another process with its own XLA thread pool: reductions may round
    # differently (measured 5e-12 relative), so numbers agree to 1e-9 and every verdict exactly
    _same_up_to_rounding(rl, rr)
    assert [r["mode"] for r in dr["rows"]] == ["vectorised", "vectorised", "sequential"]
    assert dr["mode"]["executor"] == "ray" and dl["mode"]["executor"] == "local"
    for a, b in zip(dl["variants"], dr["variants"]):
        _same_up_to_rounding(a["result"]["controller"], b["result"]["controller"])
        assert a["result"]["verification"]["passed"] == b["result"]["verification"]["passed"]


def _same_up_to_rounding(a, b, rtol=1e-9):
    """Equal structure, strings, booleans and None; numbers within ``rtol``."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), (a, b)
        for k in a:
            _same_up_to_rounding(a[k], b[k], rtol)
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), (a, b)
        for x, y in zip(a, b):
            _same_up_to_rounding(x, y, rtol)
    elif isinstance(a, float) and not isinstance(a, bool):
        assert isinstance(b, (int, float)) and b == pytest.approx(a, rel=rtol, abs=1e-12), (a, b)
    else:
        assert a == b, (a, b)


@pytest.mark.slow
def test_vectorised_sweep_interrupted_then_resumed(tmp_path, monkeypatch):
    """Interrupted right after the first variant's checkpoint: --resume tunes the rest (their
    modes planned with the whole chunk) to the uninterrupted table."""
    from experiments.cli import main
    from qftjax import integrity
    argv = ["sweep", "--config", "textbook_integrator", "--vary", "plant.parameters.k.range.1=8:10:3",
            "--n-starts", "2", "--no-progress", "--mode", "vectorised"]
    assert main(argv + ["--out", str(tmp_path / "full")]) == 0
    real = integrity.write_record           # the sweep's checked variant checkpoints

    def stop_after_first(path, *a, **kw):
        out = real(path, *a, **kw)
        if Path(path).name.startswith("variant_"):
            raise KeyboardInterrupt
        return out
    monkeypatch.setattr(integrity, "write_record", stop_after_first)
    out = tmp_path / "res"
    assert main(argv + ["--out", str(out)]) != 0
    ckpt = tmp_path / ".res.sweep-checkpoint"
    assert not out.exists() and len(list(ckpt.glob("variant_*.json"))) == 1
    monkeypatch.setattr(integrity, "write_record", real)
    assert main(argv + ["--out", str(out), "--resume"]) == 0
    a, b = _rows(tmp_path / "full")[0], _rows(out)[0]
    assert [r["mode"] for r in b["rows"]] == ["vectorised"] * 3
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]   # noqa: E731
    assert strip(a["rows"]) == strip(b["rows"])


def test_family_solver_with_mixed_flags_matches_solver_per_member():
    """Members that run phase 1 or the L-BFGS phase and members that do not (short solves) in one
    family: the phases run in batches of the members that need them; each member's result is
    still its own solve's."""
    import jax.numpy as jnp
    from optimize.family import make_family_solver
    from optimize.solver import SolverOptions, make_solver

    opts = SolverOptions(n_outer=4, n_inner=10, lbfgs_steps=10, n_feasibility=5)
    objective = lambda th: jnp.sum(th ** 2)                          # noqa: E731
    constraints = lambda th, d: jnp.stack([th[0] - d["a"], d["b"] - th[1]])   # noqa: E731
    rng = np.random.default_rng(1)
    V, B = 4, 4
    th0 = rng.normal(size=(V, B, 2))
    data = {"a": jnp.asarray(rng.uniform(0, 2, V)), "b": jnp.asarray(rng.uniform(-1, 0, V))}
    lo, hi = np.full((V, 2), -5.0), np.full((V, 2), 5.0)
    req = np.zeros((V, 2))
    feas = np.array([1, 0, 0, 0], bool)
    short = np.array([0, 1, 0, 1], bool)
    solve, _ = make_solver(objective, constraints, opts)
    fsolve, _ = make_family_solver(objective, constraints, opts)
    th, f, c, stats = fsolve(th0, data, lo, hi, req, feasibility=feas, short=short)
    for v in range(V):
        t1, f1, c1, s1 = solve(th0[v], {"a": data["a"][v], "b": data["b"][v]}, bounds=(lo[v], hi[v]),
                               required=req[v], feasibility=bool(feas[v]), short=bool(short[v]))
        np.testing.assert_allclose(th[v], t1, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(f[v], f1, rtol=1e-9, atol=1e-12)
        assert stats[v] == s1


def test_sweep_auto_mode_is_sequential_on_cpu():
    """--mode auto (the default): one by one on CPU, where the family solve is not faster."""
    import jax
    from experiments.commands.sweep import resolve_mode
    from qftjax.errors import QFTInputError
    assert resolve_mode("auto") == ("sequential" if jax.default_backend() == "cpu" else "vectorised")
    assert resolve_mode("vectorised") == "vectorised" and resolve_mode("sequential") == "sequential"
    with pytest.raises(QFTInputError, match="--mode"):
        resolve_mode("parallel")
