"""qftjax retune: --from/--set/--param-file checks (exit 2, nothing written), the TOML writer,
a warm-started retune's outputs (retune.json diffs, exports, exit code = verifier), and chaining
a retune from a retune output."""
import json
import tomllib

import pytest

from experiments import retune as rt
from experiments.cli import main
from qftjax.errors import QFTInputError

# a small vehicle problem: 2-point grid template, 4 design frequencies, 8 starts, one round
SMALL_VEHICLE = """
name = "small-vehicle"
[template]
method = "grid"
n = 2
[design]
axis = "pitch"
frequencies_rad_s = [0.5, 2, 10, 50]
phase_step_deg = 5.0
controller = { num = [0.38, 0.76, 0.38], den = [1, 0] }
prefilter = { num = [3], den = [1, 3] }
[design.tune]
integrators = 1
real_zeros = 2
proper = false
n_starts = 8
seed = 0
max_rounds = 1
discrete = true
min_root_rad_s = 0.5
n_dense = 80
n_sobol = 0
n_verify_random = 20
worst_case_random = 32
prefilter_plants = 16
[design.tune.prefilter]
real_zeros = 2
real_poles = 2
[[specs]]
type = "stability"
weight = 1.7
[[specs]]
type = "output_disturbance"
weight = { num = [2.0, 0], den = [1, 5] }
[[specs]]
type = "tracking"
upper = { num = [4.166666666666667, 25], den = [1, 8, 25] }
lower = { num = [100], den = [1, 17, 80, 100] }
[verification]
n_random = 20
seed = 1
n_frequencies = 120
[loop]
rate_hz = 400.0
derivative_filter_hz = 20.0
filter_mode = "derivative"
computation_delay_samples = 1
[vehicle]
frame = "+"
mass = { nominal = 1.5, range = [1.4, 1.6] }
ixx = { nominal = 0.029, range = [0.023, 0.035] }
iyy = { nominal = 0.029, range = [0.023, 0.035] }
tau_m = { nominal = 0.03, range = [0.02, 0.04] }
"""

# a design the tuner found for SMALL_VEHICLE (verified there): the "previous run"
PREVIOUS = {"controller": {"num": [0.19763528336883154, 0.7854870235557799, 0.3443990051884946], "den": [1.0, 0.0]},
            "prefilter": {"num": [0.2554166973141515, 3.1143116188955506, 9.493248641903149],
                          "den": [1.0, 6.178030221343136, 9.49324864190315]},
            "controller_hf_gain": 0.19763528336883154, "passed": True}


@pytest.fixture
def prev_run(tmp_path):
    """A `qftjax design`-like output: design.json whose provenance names the config file."""
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL_VEHICLE)
    d = tmp_path / "prev"
    d.mkdir()
    (d / "design.json").write_text(json.dumps({**PREVIOUS, "provenance": {"config_source": str(cfg)}}))
    return d


def _no_out(tmp_path, name="out"):
    return not (tmp_path / name).exists() and not any(p.name.startswith(f".{name}") for p in tmp_path.iterdir())


@pytest.mark.parametrize("sets,field", [
    (["vehicle.masss=1.8"], "vehicle.masss"),                         # typo: did you mean
    (["vehicel.mass=1.8"], "vehicel"),
    (["vehicle.mass.range.1=2.0", "vehicle.mass=1.8"], None),         # fine: table form first (range then replaced)
    (["vehicle.mass=1.8", "vehicle.mass.range.1=2.0"], "--set vehicle.mass.range.1"),   # through a number
    (["vehicle.iyy.nominal=0.05"], "vehicle.iyy.range"),               # nominal outside its range
    (["specs.7.weight=1.5"], "--set specs.7.weight"),
    (["vehicle.mass"], "--set"),
    (["vehicle.mass=@@"], "--set vehicle.mass"),
])
def test_bad_set_exits_2_and_writes_nothing(prev_run, tmp_path, capsys, monkeypatch, sets, field):
    if field is None:       # valid edits: stop right after validation (nothing computed here)
        import experiments.pipeline.retune as cmd
        monkeypatch.setattr(cmd, "_previous_on_new", lambda *a: (_ for _ in ()).throw(QFTInputError("stop", 0, "ok")))
    argv = ["retune", "--from", str(prev_run), "--out", str(tmp_path / "out"), "--no-progress"]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert ("stop: got 0" if field is None else field) in err[-1], err
    if sets == ["vehicle.masss=1.8"]:
        assert "did you mean 'mass'" in err[-1]
    assert _no_out(tmp_path)


def test_bad_from_and_param_file_exit_2(prev_run, tmp_path, capsys):
    out = str(tmp_path / "out")
    assert main(["retune", "--from", str(tmp_path / "missing"), "--out", out]) == 2
    assert "--from" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["retune", "--from", str(empty), "--out", out]) == 2
    assert "--from" in capsys.readouterr().err
    (empty / "design.json").write_text(json.dumps(PREVIOUS))          # no config recorded anywhere
    assert main(["retune", "--from", str(empty), "--out", out]) == 2
    assert "config.toml" in capsys.readouterr().err
    assert main(["retune", "--from", str(prev_run), "--param-file", str(tmp_path / "no.param"), "--out", out]) == 2
    assert "--param-file" in capsys.readouterr().err
    assert main(["retune", "--from", str(prev_run), "--out", str(prev_run)]) == 2
    assert _no_out(tmp_path)


def test_find_previous_reads_run_outputs(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(SMALL_VEHICLE)
    run = tmp_path / "run"
    (run / "design").mkdir(parents=True)
    (run / "design" / "design.json").write_text(json.dumps(PREVIOUS))
    (run / "summary.json").write_text(json.dumps({"config": str(cfg), "config_sha256": "0" * 64}))
    p = rt.find_previous(str(run))
    assert p["kind"] == "run" and p["config_text"] == SMALL_VEHICLE and p["config_sha256_matches"] is False
    (run / "summary.json").write_text(json.dumps({"config": "shipped:paper"}))
    assert rt.find_previous(str(run))["config_source"] == "shipped:paper"
    (run / "config.toml").write_text(SMALL_VEHICLE)                   # a saved copy wins
    assert rt.find_previous(str(run))["config_source"] == str(run / "config.toml")


def test_toml_writer_round_trips_and_set_values():
    from qftjax.config import shipped_config_text, shipped_configs
    from sims.study import STUDY_PRESETS
    for name in shipped_configs(STUDY_PRESETS):
        raw = tomllib.loads(shipped_config_text(name, STUDY_PRESETS))
        assert tomllib.loads(rt.dumps_toml(raw, "a header")) == raw
    odd = {"a": {"we ird": "x\"y\\\n", "f": [1.5e-300, float("inf"), -0.0], "t": [{"p": 1}, {"q": {"r": [True]}}]}}
    assert tomllib.loads(rt.dumps_toml(odd)) == odd
    assert rt.parse_set("vehicle.mass=1.8") == ("vehicle.mass", 1.8)
    assert rt.parse_set("vehicle.iyy.range=[0.02, 0.04]") == ("vehicle.iyy.range", [0.02, 0.04])
    assert rt.parse_set("vehicle.frame=x") == ("vehicle.frame", "x")
    assert rt.parse_set("vehicle.mass={nominal = 1.6, range = [1.5, 1.7]}")[1] == {"nominal": 1.6, "range": [1.5, 1.7]}
    raw = tomllib.loads(SMALL_VEHICLE)
    ch = rt.apply_set(raw, "vehicle.mass", 1.8)
    assert raw["vehicle"]["mass"] == 1.8 and "note" in ch
    rt.apply_set(raw, "specs.0.weight", 1.5)
    rt.apply_set(raw, "arducopter.overrides.ATC_RAT_PIT_P", 0.15)     # tables are created
    assert raw["specs"][0]["weight"] == 1.5 and raw["arducopter"] == {"overrides": {"ATC_RAT_PIT_P": 0.15}}


def test_param_file_only_keeps_verified_design_and_chains(prev_run, tmp_path, capsys):
    """Only ArduCopter gains change: the QFT problem is unchanged, the previous design verifies
    and is kept (--keep-if-verified: no tuning), exported; a retune of that output chains."""
    pf = tmp_path / "my.param"
    pf.write_text("# ArduPilot params\nATC_RAT_PIT_P,0.15\nATC_RAT_PIT_I 0.12\nMOT_THST_HOVER,0.35\n")
    out = tmp_path / "r1"
    rc = main(["retune", "--from", str(prev_run), "--param-file", str(pf), "--set", "vehicle.mass=1.55",
               "--keep-if-verified", "--out", str(out), "--no-progress"])
    r = json.loads((out / "retune.json").read_text())
    assert rc == 0 == r["exit_code"] and r["verified"] is True
    assert r["problem_change"]["qft_problem_changed"] is False
    assert r["problem_change"]["vehicle_changes"]["mass"]["enters_qft_plant"] is False
    eff = r["param_file_effect"]
    assert eff["arducopter_parameters"] == {"ATC_RAT_PIT_I": 0.12, "ATC_RAT_PIT_P": 0.15}
    assert eff["unknown_ignored"] == ["MOT_THST_HOVER"] and "none" in eff["qft_problem"]
    assert r["warm_start"]["kept_previous"] is True and r["warm_start"]["tuned"] is False
    assert r["controller"]["max_abs_diff"] == 0.0
    assert r["exports"] == ["design/controller_sos.json", "design/qft_controller.h"]
    assert (out / "design" / "qft_controller.h").is_file() and (out / "design" / "controller_sos.json").is_file()
    saved = tomllib.loads((out / "config.toml").read_text())
    assert saved["arducopter"]["param_file"] == str(pf.resolve()) and saved["vehicle"]["mass"] == 1.55
    assert saved["design"]["controller"] == PREVIOUS["controller"]
    assert "VERIFIED" in capsys.readouterr().out
    # chain: a retune output is itself a --from
    out2 = tmp_path / "r2"
    rc2 = main(["retune", "--from", str(out), "--set", "vehicle.iyy.nominal=0.03", "--keep-if-verified",
                "--set", 'certify.requirements=["frequency"]', "--certify", "--certify-n", "8",
                "--out", str(out2), "--no-progress"])
    r2 = json.loads((out2 / "retune.json").read_text())
    assert r2["from"]["kind"] == "retune" and r2["from"]["config_source"] == str(out / "config.toml")
    assert r2["problem_change"]["qft_problem_changed"] is True
    assert rc2 == (0 if r2["verified"] else 1)
    if r2["verified"]:      # the certificate (frequency checks only, 8 samples) of the verified design
        cert = json.loads((out2 / "certify" / "certificate.json").read_text())
        assert r2["certify"]["n_samples"] == cert["n_samples"] == 8
        assert r2["certify"]["certified"] == cert["certified"]
    assert tomllib.loads((out2 / "config.toml").read_text())["arducopter"]["param_file"] == str(pf.resolve())


@pytest.mark.slow
def test_tuned_retune_diffs_exports_and_chain(prev_run, tmp_path):
    """A changed vehicle (inertia up, heavier) is re-tuned warm-started; the exit code is the
    verifier's; exports exist exactly when verified; a second retune chains on the first."""
    out = tmp_path / "r1"
    rc = main(["retune", "--from", str(prev_run), "--set", "vehicle.mass=1.8",
               "--set", "vehicle.iyy={nominal = 0.032, range = [0.026, 0.038]}", "--out", str(out), "--no-progress"])
    r = json.loads((out / "retune.json").read_text())
    ver = json.loads((out / "design" / "verification.json").read_text())
    assert rc == (0 if ver["passed"] else 1) == r["exit_code"] and r["verified"] == ver["passed"]
    assert r["problem_change"]["qft_problem_changed"] and r["problem_change"]["vehicle_changes"]["iyy"]["enters_qft_plant"]
    ws = r["warm_start"]
    assert ws["tuned"] and ws["used"] and ws["reference_start_round1"] is not None
    c = r["controller"]
    assert c["previous"] == PREVIOUS["controller"] and len(c["num"]) == 3
    for e in c["num"] + c["den"]:
        assert e["abs_diff"] == pytest.approx(e["new"] - e["previous"])
    kf = r["key_figures"]
    assert kf["controller_hf_gain"]["previous"] == pytest.approx(PREVIOUS["controller_hf_gain"])
    assert kf["verification_passed"]["new"] == ver["passed"]
    assert "crossover_rad_s" in kf["sampled"] and "min_phase_margin_deg" in kf["continuous"]
    assert [s["key"] for s in r["set"]] == ["vehicle.mass", "vehicle.iyy"]
    assert (out / "design" / "qft_controller.h").is_file() == ver["passed"]
    out2 = tmp_path / "r2"
    rc2 = main(["retune", "--from", str(out), "--set", "vehicle.tau_m.nominal=0.032", "--out", str(out2),
                "--no-progress"])
    r2 = json.loads((out2 / "retune.json").read_text())
    assert rc2 == r2["exit_code"] and r2["from"]["kind"] == "retune"
    d1 = json.loads((out / "design" / "design.json").read_text())
    assert r2["controller"]["previous"]["num"] == d1["controller"]["num"]
    # an unreachable stability weight: the retune fails verification -> exit 1, outputs kept, nothing exported
    out3 = tmp_path / "r3"
    rc3 = main(["retune", "--from", str(out), "--set", "specs.0.weight=1.05", "--n-starts", "4", "--out", str(out3),
                "--no-progress"])
    r3 = json.loads((out3 / "retune.json").read_text())
    assert rc3 == r3["exit_code"] == (0 if r3["verified"] else 1)
    if not r3["verified"]:
        assert r3["exports"] == [] and not (out3 / "design" / "qft_controller.h").exists()
        assert r3["key_figures"]["verification_passed"]["new"] is False
