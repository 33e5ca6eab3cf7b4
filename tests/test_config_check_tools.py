"""``qftjax config check`` validates what the commands read beyond the study loader: ``[tuning]``
as ``qftjax tune`` parses it, and the certificate seed against the tuning's seeds (the same
messages the commands give)."""
import pytest

from experiments.cli import main

from _configs import config_text

CASES = [
    ({"tuning.steps": 0}, "tuning.steps: got 0"),
    ({"tuning.learning_rate": -0.1}, "tuning.learning_rate: got -0.1"),
    ({"tuning.qft": "bogus"}, "tuning.qft: got 'bogus'"),
    ({"tuning.seeds": {"train": 5, "validation": 5, "test": 7}}, "three different seeds"),
    ({"tuning.train_scenarios": []}, "tuning.train_scenarios: got []"),
    ({"tuning.weights": {"attitude_aad": "x"}}, "tuning.weights.attitude_aad: got 'x'"),
    ({"tuning.stpes": 3}, "did you mean 'steps'"),
    ({"tuning.cvar_alpha": 1.0}, "tuning.cvar_alpha: got 1.0"),
    ({"tuning.position_integral": "yes"}, "tuning.position_integral: got 'yes'"),
    ({"certify.seed": 4242, "tuning.seeds.test": 4242}, "tuning.seeds.test"),
]


@pytest.mark.parametrize("edits,message", CASES, ids=[next(iter(e)) + "-" + str(i) for i, (e, _) in enumerate(CASES)])
def test_config_check_refuses_bad_tool_sections(tmp_path, capsys, edits, message):
    f = tmp_path / "c.toml"
    f.write_text(config_text("paper", edits))
    assert main(["config", "check", str(f)]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"qftjax config: error: {f}: ") and message in last, last


def test_config_check_accepts_the_shipped_config(capsys):
    assert main(["config", "check", "paper"]) == 0
    assert "paper: OK" in capsys.readouterr().out
