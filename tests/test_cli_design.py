"""The qftjax command: design outputs, config listing, bad input (exit 2, nothing written)."""
import json

import pytest

from experiments.cli import main

SMALL = """
name = "small"
[plant]
num = ["k"]
den = ["tau", "1", "0", "0"]
[plant.parameters]
k = { nominal = 35.0, range = [28.6, 43.5] }
tau = { nominal = 0.03, range = [0.02, 0.04] }
[template]
method = "grid"
n = 3
[design]
frequencies_rad_s = [0.5, 2, 10, 50]
phase_step_deg = 5.0
controller = { num = [0.38, 0.76, 0.38], den = [1, 0] }
prefilter = { num = [3], den = [1, 3] }
[[specs]]
type = "stability"
weight = 1.2
[[specs]]
type = "output_disturbance"
weight = { num = [1.5, 0], den = [1, 5] }
[verification]
n_random = 20
n_frequencies = 120
"""


def test_design_writes_all_outputs(tmp_path):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    out = tmp_path / "out"
    rc = main(["design", "--config", str(cfg), "--out", str(out), "--no-progress"])
    v = json.loads((out / "verification.json").read_text())
    assert rc == (0 if v["passed"] else 1)
    assert v["n_plants_checked"] == 10 + 20 and v["n_frequencies_checked"] >= 120
    assert {s["name"] for s in v["specs"]} == {"stability", "output_disturbance"}
    for s in v["specs"]:
        assert set(s) >= {"name", "passed", "worst_margin_db", "worst_frequency_rad_s", "worst_plant"}
    assert {"all_stable", "min_phase_margin_deg", "min_gain_margin_db"} <= set(v["stability"])
    d = json.loads((out / "design.json").read_text())
    assert d["controller"]["num"] == [0.38, 0.76, 0.38] and d["controller_hf_gain"] == pytest.approx(0.38)
    b = json.loads((out / "bounds.json").read_text())
    assert len(b["frequencies"]) == 4 and len(b["phases_deg"]) == 73
    assert (out / "nichols.png").stat().st_size > 10_000 and (out / "bode_envelopes.png").exists()


@pytest.mark.parametrize("edit,field", [
    (("range = [28.6, 43.5]", "range = [43.5, 28.6]"), "plant.parameters.k.range"),
    (('type = "stability"', 'type = "robustness"'), "specs[0].type"),
    (('num = ["k"]', 'num = ["k*zeta"]'), "plant.num[0]"),
    (("frequencies_rad_s = [0.5, 2, 10, 50]", "frequencies_rad_s = [0, 2]"), "design.frequencies_rad_s"),
    (('num = ["k"]', 'num = ["k", "0", "0", "0", "0"]'), "plant"),
    (("n_random = 20", "n_random = -1"), "verification.n_random"),
])
def test_bad_config_exits_2_and_writes_nothing(tmp_path, capsys, edit, field):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(SMALL.replace(*edit))
    out = tmp_path / "out"
    assert main(["design", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert field in err
    assert not out.exists() and not any(p.name.startswith(".out") for p in tmp_path.iterdir())


def test_config_show_and_list(capsys):
    assert main(["config", "list"]) == 0
    assert "paper" in capsys.readouterr().out.split()
    assert main(["config", "show", "paper"]) == 0
    text = capsys.readouterr().out
    assert "[RECON]" in text and "[vehicle]" in text and "[loop]" in text
    assert main(["config", "show", "nope"]) == 2
    assert main(["config", "check", "paper"]) == 0


def test_missing_config_file(tmp_path, capsys):
    assert main(["design", "--config", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "--config" in capsys.readouterr().err
