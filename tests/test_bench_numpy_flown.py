"""Benchmark sim_throughput's NumPy reference of the flown stacks (experiments.benchmarks.numpy_flown)
is the JAX simulator's model: both sides fly the same samples of paper.toml's scenarios in float64
with everything on (sensor noise, Dryden turbulence, the navigation filter; the hanging mass where
the case has one) and the NumPy side replays the JAX side's counter-based Threefry draws
(``noise="threefry"``: same key words, counters and streams), and their trajectories (every
position tick: position, velocity, attitude, rates, rotor speeds, setpoints, reference, navigation
estimate), metrics and status agree.

Tolerance: |NumPy - JAX| <= 1e-9 * (1 + max |JAX|) per recorded quantity. The two sides compute the
same operations in a different order (XLA fusion and reassociation, reduction order) with different
erf^-1 and 1/sqrt implementations, so they differ by float64 rounding (~1e-16 per operation)
carried through the closed loop: measured <= ~3e-15 relative over these 1 s flights. Any modelling
difference is many orders above the tolerance: one sensor-noise draw is 1.7e-3 rad of attitude,
the second test shows that other draws of the same noise already move every trajectory by far more
than the tolerance.

(slow) ``qftjax bench --quick --only sim_throughput``: the ``flown`` rows' JSON (quick mode times
no gradient: its compile alone takes minutes on a shared 2-core CPU).
"""
import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

TOL = 1e-9
FIELDS = ("pos", "vel", "euler", "rates", "rotor", "sp", "ref_pos", "est_pos")


def _flight(case: str, stack: str, duration_s: float = 1.0):
    """(JAX result, NumPy sim after the flight) of 2 plants x 2 wind cases of ``case``."""
    from experiments.benchmarks.numpy_flown import FlownNumpySim
    from experiments.benchmarks.sim_throughput import flown_case
    from sims.environment.disturbances import Disturbance, hanging_mass
    from sims.environment.wind import make_wind_cases
    from sims.rollout import cross, reference_table, rollout
    from sims.scenarios import scenario_cases
    fc = flown_case("square", 0.1)         # the stacks exactly as the benchmark flies them
    study = fc.study
    tree, make, _ = fc.stacks[stack]
    ctrl = make(tree)
    if case == "square":                   # the mission's first leg (a short start hold)
        c = scenario_cases("square", study.scenario("square").with_overrides(start_hold_s=0.2))[0]
        dist, windy = Disturbance(), True
    else:                                  # the hanging mass, released early enough to act
        c = next(c for c in scenario_cases("disturbance", study.scenario("disturbance")) if c.name == case)
        dist, windy = hanging_mass(0.1, 0.63, 3, release_s=0.1, hang_s=0.3, removal_s=0.3), case == "hover"
    cfg = replace(study.sim, duration_s=duration_s, dtype="float64", record_every=1, mode=c.mode,
                  workers=1, turbulence=windy)
    tab = reference_table(c.trajectory, cfg)
    wc = study.wind if windy else replace(study.wind, mean_speed_kmh=0.0, mean_speed_spread_kmh=0.0,
                                         turbulence="none", w20_m_s=None, sigma_m_s=None)
    p, w = cross(study.vehicle.sample_params(2, seed=3, dtype=jnp.float64),
                 make_wind_cases(wc, 2, cfg.dt_att, seed=4, dtype=jnp.float64))
    key = jax.random.key(7)
    res = jax.jit(lambda p, w, ctrl, tab, d: rollout(p, w, ctrl, tab, d, cfg, key, study.sensors,
                                                     navigation=study.navigation))(p, w, ctrl, tab, dist)
    sim = lambda noise: FlownNumpySim(p, w, ctrl, tab, dist, cfg, study.sensors, study.navigation,  # noqa: E731
                                      dtype=np.float64, noise=noise, key=key, record=True)
    return res, sim


def _check(res, sim):
    ser = sim.series()
    for k in FIELDS:
        a = np.asarray(res.series[k])
        assert ser[k].shape == a.shape, k
        err = np.max(np.abs(ser[k] - a))
        assert err <= TOL * (1.0 + np.max(np.abs(a))), f"{k}: max |numpy - jax| = {err:.3g}"
    for k, v in sim.metrics().items():
        np.testing.assert_allclose(v, np.asarray(res.metrics[k]), rtol=TOL, atol=TOL, err_msg=k)
    np.testing.assert_array_equal(sim.final_status(), np.asarray(res.status))
    return ser


@pytest.mark.parametrize("stack", ["qft_fuzzy", "arducopter"])
def test_square_mission_trajectories_agree(stack):
    """Free flight on the square mission's S-curve in wind: turbulence, sensors, navigation, the
    fuzzy integral/feedforward paths, ArduCopter's every-tick loop and path clock."""
    res, make_sim = _flight("square", stack)
    sim = make_sim("threefry")
    sim.run()
    ser = _check(res, sim)
    assert np.all(np.asarray(res.status) == 0)
    moved = np.max(np.abs(ser["ref_pos"][:, -1, :2] - ser["ref_pos"][:, 0, :2]))
    assert moved > 0.02                    # the reference moves (jerk-limited start) within the flight
    # the check has teeth: the same model with other draws of the same noise is far outside it
    other = make_sim("generator")
    other.run()
    gap = np.max(np.abs(other.series()["euler"] - np.asarray(res.series["euler"])))
    assert gap > 1e3 * TOL * (1.0 + np.max(np.abs(np.asarray(res.series["euler"]))))


@pytest.mark.parametrize("case,stack", [("hover", "qft_fuzzy"), ("gimbal", "arducopter")])
def test_hanging_mass_trajectories_agree(case, stack):
    """The hanging mass (snatch, weight, removal): in hover in wind, and on the gimbal."""
    res, make_sim = _flight(case, stack)
    sim = make_sim("threefry")
    sim.run()
    ser = _check(res, sim)
    # the mass acts: the disturbed (pitch) axis leaves level by more than the noise alone
    assert np.max(np.abs(ser["euler"][..., 1])) > np.radians(2.0)


def test_threefry_replica_is_bit_exact():
    from experiments.benchmarks.numpy_flown import threefry2x32
    from sims.rng import threefry2x32 as jax_threefry
    k = np.random.default_rng(0).integers(0, 2 ** 32, (2, 64), dtype=np.uint64).astype(np.uint32)
    a = threefry2x32(k[0], k[1], np.uint32(12345), np.uint32(3 * 65536 + 2))
    b = jax_threefry(k[0], k[1], np.uint32(12345), np.uint32(3 * 65536 + 2))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, np.asarray(y))


@pytest.mark.slow
def test_bench_quick_flown_rows(tmp_path):
    from experiments.cli import main
    assert main(["bench", "--only", "sim_throughput", "--quick", "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "sim_throughput.json").read_text())
    rows = r["flown"]
    assert {row["stack"] for row in rows} == {"qft_fuzzy", "arducopter"}
    for row in rows:
        for k in ("batch", "plant_steps_per_s", "numpy_plant_steps_per_s", "gradient_over_forward",
                  "substeps", "compile_s", "scenario", "flight_s"):
            assert k in row, k
        assert row["plant_steps_per_s"] > 0 and row["numpy_plant_steps_per_s"] > 0
        assert row["numpy_threefry_plant_steps_per_s"] > 0
        assert row["gradient_over_forward"] is None          # quick mode: no gradient (compile)
        assert row["substeps"] == r["flown_config"]["substeps"] == 4
        assert row["plant_steps_per_s"] == pytest.approx(row["batch"] * row["ticks"] / row["run_s"])
    assert [row["stack"] for row in r["simple_pid"]] == ["simple_pid"] * len(r["simple_pid"])


def test_fuzzy_inference_matches_qftjax():
    """The NumPy centroid inference on tuned-like maps: uneven breakpoints, output breakpoints
    beyond the ±1 range (the universe widens), another rule table on one axis."""
    from dataclasses import replace as dc_replace

    from experiments.benchmarks.numpy_flown import FuzzyPosition
    from qftjax.fuzzy import make_controller
    from sims.controllers.fuzzy_position import FuzzyPositionConfig
    pos = FuzzyPositionConfig().build(1.5)
    rules = tuple(tuple(max(-2, min(2, i - j)) for j in range(-2, 3)) for i in range(-2, 3))
    x = make_controller([-1.3, -0.4, 0.05, 0.6, 1.0], [-1.0, -0.7, 0.0, 0.2, 1.4], [-1.2, -0.3, 0.1, 0.5, 1.6],
                        0.3, 0.6, 0.2, 0.01, rules=rules)
    pos = dc_replace(pos, x=x)
    rng = np.random.default_rng(1)
    err, rate = rng.normal(0, 3, (3, 2000)), rng.normal(0, 2, (3, 2000))
    got = FuzzyPosition(pos, 2000, np.float64).infer(err, rate)
    for a, c in enumerate((pos.x, pos.y, pos.z)):
        want = np.asarray(jax.vmap(c)(jnp.asarray(err[a]), jnp.asarray(rate[a])))
        np.testing.assert_allclose(got[a], want, rtol=1e-12, atol=1e-12 * np.max(np.abs(want)))
