"""Benchmark sim_profile: each variant takes away exactly its part (fast), and (slow) the quick run
through ``qftjax bench``: rows for both stacks, positive rates, the ablation relative to as-flown."""
import json
from dataclasses import replace

import pytest


def test_variants_take_away_their_part():
    from experiments.benchmarks.sim_profile import VARIANTS, _variant
    from sims.sim_config import SimConfig
    cfg, nav = replace(SimConfig(), substeps=4, turbulence=True, sensor_noise=True), object()
    got = {v: _variant(v, cfg, nav) for v in VARIANTS}
    assert got["as_flown"] == (cfg, nav)
    assert got["substeps_1"] == (replace(cfg, substeps=1), nav)
    assert got["no_navigation"] == (cfg, None)
    assert got["no_turbulence"] == (replace(cfg, turbulence=False), nav)
    assert got["no_sensor_noise"] == (replace(cfg, sensor_noise=False), nav)
    assert got["bare"] == (replace(cfg, substeps=1, turbulence=False, sensor_noise=False), None)
    with pytest.raises(ValueError, match="variant 'x'"):
        _variant("x", cfg, nav)


@pytest.mark.slow
def test_bench_quick(tmp_path):
    from experiments.cli import main
    assert main(["bench", "--only", "sim_profile", "--quick", "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "sim_profile.json").read_text())
    assert {(x["stack"], x["variant"]) for x in r["rows"]} == {
        (s, v) for s in ("qft_fuzzy", "arducopter") for v in ("as_flown", "bare")}
    for x in r["rows"]:
        assert x["plant_steps_per_s"] > 0 and x["run_s"] > 0 and x["compile_s"] > 0
        assert x["plant_steps_per_s"] == pytest.approx(x["batch"] * x["ticks"] / x["run_s"])
    for parts in r["ablation"].values():
        assert parts["as_flown"]["speedup"] == pytest.approx(1.0)
        assert parts["bare"]["speedup"] > 0
