"""Benchmark sweep_family: the family (inertia scaled with mass), the comparison, and (slow) the
quick run through ``qftjax bench``."""
import json

import numpy as np
import pytest


def test_family_scales_inertia_with_mass():
    from experiments.benchmarks.sweep_family import family
    masses, members = family(3, n_starts=2, max_rounds=1)
    np.testing.assert_allclose(masses, [1.2, 1.8, 2.4])
    assert members[0].plant.box.names[0] == "iyy"
    noms = [m.plant.box.nominal[0] for m in members]
    los = [m.plant.box.lower[0] for m in members]
    np.testing.assert_allclose(np.asarray(los) / los[0], np.asarray(masses) / masses[0], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(noms) / noms[0], np.asarray(masses) / masses[0], rtol=1e-12)
    assert all(m.options.n_starts == 2 and m.options.max_rounds == 1 for m in members)


def test_compare():
    from experiments.benchmarks.sweep_family import compare
    res = lambda g, p: [{"hf_gain": x, "passed": y, "status": "verified" if y else "not_verified",   # noqa: E731
                         "rounds": 1, "family_mode": "vectorised"} for x, y in zip(g, p)]
    seq = {"cold": {"wall_time_s": 10.0, "results": res([1.0, 2.0], [True, False])},
           "warm": {"wall_time_s": 4.0, "results": res([1.0, 2.0], [True, False])}}
    vec = {"cold": {"wall_time_s": 5.0, "results": res([1.0, 2.002], [True, False])},
           "warm": {"wall_time_s": 1.0, "results": res([1.0, 2.002], [True, False])}}
    c = compare(seq, vec)
    assert c["speedup_warm"] == 4.0 and c["speedup_cold"] == 2.0
    assert abs(c["max_rel_hf_gain_diff"] - 1e-3) < 1e-12 and c["verdicts_agree"] and c["cold_equals_warm"]
    assert c["max_rel_hf_gain_diff_verified"] == 0.0      # the differing member is not verified


@pytest.mark.slow
def test_bench_quick(tmp_path):
    from experiments.cli import main
    assert main(["bench", "--only", "sweep_family", "--quick", "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "sweep_family.json").read_text())
    assert "comparison" in r, r.get("summary")
    c = r["comparison"]
    assert c["verdicts_agree"] and c["statuses_agree"] and c["max_rel_hf_gain_diff"] <= 1e-6
    assert c["n_vectorised_members"] == r["family"]["n_members"] == 3
    # the configured quick family: 3 members of 4 starts and one round, each result there
    from experiments.commands.sweep import DEFAULT_CHUNK
    seq, vec = r["sequential"], r["vectorised"]
    for m in (seq, vec):
        assert (m["n_members"], m["n_starts"], m["max_rounds"]) == (3, 4, 1)
        np.testing.assert_allclose(m["masses_kg"], [1.2, 1.8, 2.4])
        for phase in ("cold", "warm"):
            assert len(m[phase]["results"]) == 3 and all(x["rounds"] == 1 for x in m[phase]["results"])
    assert seq["chunk_size"] is None and vec["chunk_size"] == DEFAULT_CHUNK
    # the comparison is of these runs: speed-ups are the ratios of their wall times, the verified
    # counts those of their results; the one-by-one search time is part of its wall time
    for phase in ("cold", "warm"):
        assert c[f"speedup_{phase}"] == pytest.approx(seq[phase]["wall_time_s"] / vec[phase]["wall_time_s"], rel=1e-12)
        assert seq[phase]["search_time_s"] <= seq[phase]["wall_time_s"] and vec[phase]["search_time_s"] is None
    assert c["n_verified"] == {"sequential": sum(x["passed"] for x in seq["warm"]["results"]),
                               "vectorised": sum(x["passed"] for x in vec["warm"]["results"])}
    assert c["n_verified"]["sequential"] == c["n_verified"]["vectorised"]        # verdicts agree
    assert c["cold_equals_warm"]
