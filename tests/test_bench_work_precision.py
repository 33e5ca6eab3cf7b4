"""Benchmark work_precision: the error bookkeeping and the rule (fast), and (slow) the quick run
through ``qftjax bench``: the table has the 1/2/4-substep settings and the reference, the errors
are finite and non-negative, and the chosen setting is the one the rule picks from the table."""
import json
import math

import pytest


def test_abs_error_and_rule():
    from experiments.benchmarks import work_precision as wp
    assert wp.abs_error(1.0, 1.5) == 0.5
    assert wp.abs_error(math.inf, math.inf) == 0.0 and wp.abs_error(None, None) == 0.0
    assert wp.abs_error(1.0, math.inf) == math.inf and wp.abs_error(None, 1.0) == math.inf
    ref = {"a/att_aad_deg/roll": dict(unit="deg", rule=True, values={"qft_fuzzy": 0.5, "arducopter": 0.7}),
           "a/pos_aad_m/x": dict(unit="m", rule=True, values={"qft_fuzzy": 0.10, "arducopter": 0.30}),
           "a/pos_peak_m": dict(unit="m", rule=False, values={"qft_fuzzy": 1.0, "arducopter": 1.0}),
           "sq/monte_carlo/pos_aad_m_mean/x": dict(unit="m", rule=True, values={"qft_fuzzy": 0.1, "arducopter": 0.1})}
    small = wp.smallest_differences(ref)
    assert small["deg"]["difference"] == pytest.approx(0.2) and small["m"]["difference"] == pytest.approx(0.2)
    tol = wp.tolerances(small)
    assert tol["deg"] == pytest.approx(1e-3) and tol["m"] == pytest.approx(1e-3)   # the caps bind


def _rule_choice(table):
    cands = sorted((r for r in table if r["dtype"] == "float32" and r["substeps"] in (1, 2, 4)),
                   key=lambda r: r["substeps"])
    return next((r["substeps"] for r in cands if r["passes"]), None)


@pytest.mark.slow
def test_bench_quick(tmp_path):
    from experiments.cli import main
    assert main(["bench", "--only", "work_precision", "--quick", "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "work_precision.json").read_text())
    assert r["quick"] is True
    table = {row["setting"]: row for row in r["table"]}
    for s in ("float32_x1", "float32_x2", "float32_x4", r["reference"]["setting"]):
        assert s in table, sorted(table)
    assert table[r["reference"]["setting"]].get("reference") is True
    tol = r["tolerance"]
    assert set(tol) >= {"deg", "m"} and all(v > 0 for v in tol.values())
    assert tol["deg"] <= 1e-3 and tol["m"] <= 1e-3
    for u, d in r["smallest_stack_difference"].items():
        cap = 1e-3 if u != "s" else math.inf
        assert d["difference"] > 0 and tol[u] == pytest.approx(min(0.01 * d["difference"], cap))
    for row in r["settings_detail"]:
        rule = [m for m in row["metrics"].values() if m["rule"]]
        assert rule
        for m in row["metrics"].values():
            assert m["error"] is not None and math.isfinite(m["error"]) and m["error"] >= 0
        for m in rule:     # the pass flag is the rule applied to the table's own numbers
            assert m["tolerance"] == tol[m["unit"]]
            assert m["ratio_to_tolerance"] == pytest.approx(m["error"] / m["tolerance"])
        assert row["passes"] == all(m["error"] <= m["tolerance"] for m in rule)
        for fs in row["final_states"].values():
            for q in ("pos_m", "att_deg", "vel_m_s", "omega_rad_s"):
                assert fs[q]["max"] is not None and math.isfinite(fs[q]["max"]) and fs[q]["max"] >= 0
        c = row["cost"]
        assert c["simulate_s"] > 0 and c["plant_steps_per_s"] > 0
        assert row["repeat_bitwise_equal"] is True
    # the float32 runs differ from the reference (rounding at least), the float64 check far less
    assert table["float32_x1"]["final_state_max"]["pos_m"] > 0
    probe = {row["setting"]: row for row in r["cost_probe"]["rows"]}
    assert sorted(probe) == ["float32_x1", "float32_x2", "float32_x4"]
    assert all(row["plant_steps_per_s"] > 0 for row in probe.values())
    study_row = probe.get(f"float32_x{r['study_substeps']}")     # the study's own setting, if a candidate
    assert study_row is None or study_row["speedup_vs_study_setting"] == pytest.approx(1.0)
    assert r["chosen_substeps"] == _rule_choice(r["table"])
    assert r["reference_convergence"]["check"] == r["reference_check"]
