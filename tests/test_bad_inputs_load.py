"""The last bad inputs of issue 28 (item 5), each refused when the file is loaded, by ``qftjax
config check`` and by every command that reads it, with the same one-line QFTInputError naming
the key, the value and what is allowed (exit 2, no output directory, no work started):

- a [tuning] sample count that sizes the simulator batch beyond the memory budget;
- a QFT-only file (``[design]``, ``[[specs]]``, neither ``[plant]`` nor ``[vehicle]``);
- an improper ``[design.tune.prefilter]`` (more zeros than poles);
- ``[verification] n_frequencies = 10**10``: the budget names that key, not ``n_random``;
- ``[certify] seed`` equal to a [tuning] seed (``qftjax certify`` refused it only in config check).
Only loading runs here: no template, tuning, simulation or certificate."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from experiments.cli import main
from qftjax.errors import QFTInputError
from sims.study import load_study

from _configs import config_text

BUDGET_GB = "16"          # a fixed memory budget: the same verdicts on every machine

QFT_ONLY = """
name = "qft-only"
[design]
frequencies_rad_s = [0.5, 2.0, 10.0]
controller = { num = [0.38, 0.76, 0.38], den = [1, 0] }
[[specs]]
type = "stability"
weight = 1.2
"""

# (id, paper edits, expected key, value shown, words of the allowed text, commands that read it)
CASES = [
    ("train_plants", {"tuning.train_plants": 10 ** 9}, "tuning.train_plants", "1000000000",
     "training batch", ("tune", "run", "certify")),
    ("train_wind", {"tuning.train_wind": 10 ** 9}, "tuning.train_wind", "1000000000", "training batch", ("tune",)),
    ("train_duration", {"tuning.train_duration_s": 1e8}, "tuning.train_duration_s", "100000000.0",
     "training batch", ("tune",)),
    ("validation_plants", {"tuning.validation_plants": 10 ** 8}, "tuning.validation_plants", "100000000",
     "validation batch", ("tune",)),
    ("validation_wind", {"tuning.validation_wind": 10 ** 8}, "tuning.validation_wind", "100000000",
     "validation batch", ("tune",)),
    ("test_plants", {"tuning.test_plants": 10 ** 8}, "tuning.test_plants", "100000000", "test batch", ("tune",)),
    ("test_wind", {"tuning.test_wind": 10 ** 8}, "tuning.test_wind", "100000000", "test batch", ("tune",)),
    ("prefilter_improper", {"design.tune.prefilter": {"real_zeros": 3, "real_poles": 1}}, "design.tune.prefilter",
     "'3 zeros > 1 poles'", "a proper prefilter", ("design", "tune", "run")),
    ("prefilter_complex_zeros", {"design.tune.prefilter": {"complex_zeros": 1}}, "design.tune.prefilter",
     "'2 zeros > 1 poles'", "a proper prefilter", ("design",)),
    ("prefilter_integrator", {"design.tune.prefilter": {"integrators": 1, "real_poles": 2}},
     "design.tune.prefilter.integrators", "1", "no integrators", ("design",)),
    ("n_frequencies", {"verification.n_frequencies": 10 ** 10}, "verification.n_frequencies", "10000000000",
     "frequencies needs about", ("design", "run")),
    ("n_random", {"verification.n_random": 10 ** 12}, "verification.n_random", "1000000000000",
     "plants", ("design",)),
    ("certify_seed_clash", {"certify.seed": 4242, "tuning.seeds.test": 4242}, "certify.seed", "4242",
     "tuning.seeds.test", ("certify", "run")),
]


@pytest.fixture(autouse=True)
def fixed_budget(monkeypatch):
    monkeypatch.setenv("QFTJAX_MEMORY_BUDGET_GB", BUDGET_GB)


@pytest.fixture
def no_work(monkeypatch):
    """Every command's first costly step replaced by a stub that fails the test: a refusal must
    come before any of it."""
    import experiments.design_study as design_study
    import experiments.pipeline.certify as certify
    import experiments.pipeline.run as run
    import optimize.joint as joint

    def stub(name):
        def started(*args, **kwargs):
            raise AssertionError(f"{name} started before the bad input was refused")
        return started
    monkeypatch.setattr(design_study, "run_design", stub("run_design"))
    monkeypatch.setattr(joint, "tune_study", stub("tune_study"))
    monkeypatch.setattr(certify, "write_certificate", stub("certify"))
    monkeypatch.setattr(certify, "_tuned", stub("certify's design stage"))
    monkeypatch.setattr(run, "stages", stub("run's stages"))


def _argv(command: str, cfg, out) -> list[str]:
    if command == "config":
        return ["config", "check", str(cfg)]
    return [command, "--config", str(cfg), "--out", str(out), "--no-progress"]


def _refused_line(capsys, command, cfg, field, value) -> str:
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert lines, "no error message"
    last = lines[-1]
    assert last.startswith(f"qftjax {command}: error: {cfg}: {field}: got {value}; "), last
    return last


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_refused_by_config_check_and_every_command(tmp_path, capsys, no_work, case):
    _, edits, field, value, allowed, commands = case
    cfg = tmp_path / "bad.toml"
    cfg.write_text(config_text("paper", edits))
    for command in ("config",) + commands:
        out = tmp_path / "runs" / command / "result"
        assert main(_argv(command, cfg, out)) == 2, command
        last = _refused_line(capsys, command, cfg, field, value)
        assert allowed in last, last
        assert not (tmp_path / "runs").exists(), f"{command} left an output directory"


def test_budget_names_the_key_that_drives_the_estimate(tmp_path):
    """Two keys of one product estimate: the one furthest above its default is named."""
    for edits, field in [({"verification.n_frequencies": 10 ** 10}, "verification.n_frequencies"),
                         ({"verification.n_random": 10 ** 12}, "verification.n_random"),
                         ({"verification.n_random": 10 ** 6, "verification.n_frequencies": 10 ** 9},
                          "verification.n_frequencies"),
                         ({"tuning.train_plants": 10 ** 6, "tuning.train_wind": 10 ** 4}, "tuning.train_plants"),
                         ({"tuning.train_plants": 10 ** 3, "tuning.train_duration_s": 1e6}, "tuning.train_duration_s")]:
        cfg = tmp_path / "c.toml"
        cfg.write_text(config_text("paper", edits))
        with pytest.raises(QFTInputError) as e:
            st = load_study(str(cfg))
            from optimize.joint.config import tuning_config
            tuning_config(st)
        assert e.value.field == field, (edits, str(e.value))
        assert "iB of memory" in e.value.allowed and e.value.source == str(cfg)


def test_large_but_feasible_tuning_batches_load(tmp_path):
    """The budget refuses the impossible only: 2000 training flights (about 1 GiB) load."""
    from optimize.joint.config import tuning_config
    cfg = tmp_path / "big.toml"
    cfg.write_text(config_text("paper", {"tuning.train_plants": 1000, "tuning.test_plants": 200}))
    t = tuning_config(load_study(str(cfg)))
    assert t.train_plants == 1000 and t.test_plants == 200


def test_qft_only_file_is_refused_naming_plant(tmp_path, capsys, no_work):
    cfg = tmp_path / "qft_only.toml"
    cfg.write_text(QFT_ONLY)
    for command in ("config", "design", "run"):
        out = tmp_path / "runs" / command
        assert main(_argv(command, cfg, out)) == 2
        last = _refused_line(capsys, command, cfg, "plant", "None")
        assert "[plant]" in last and "[vehicle]" in last and "neither" in last
        assert not (tmp_path / "runs").exists()


def test_stated_vehicle_or_plant_loads(tmp_path, capsys):
    """The same problem with an explicit (empty) [vehicle], or with a [plant], loads; the
    shipped configs (all state one of them) pass config check."""
    cfg = tmp_path / "with_vehicle.toml"
    cfg.write_text(QFT_ONLY + "[vehicle]\n")
    assert load_study(str(cfg)).problem.plant.box.names == ("iyy", "tau_m")
    cfg = tmp_path / "with_plant.toml"
    cfg.write_text(QFT_ONLY + '[plant]\nnum = ["k"]\nden = ["1", "1", "0"]\n'
                              "[plant.parameters]\nk = { nominal = 2.0, range = [1.0, 3.0] }\n")
    assert load_study(str(cfg)).problem.plant.box.names == ("k",)
    from sims.study import shipped_studies
    for name in shipped_studies():
        assert main(["config", "check", name]) == 0, name
        assert f"{name}: OK" in capsys.readouterr().out


@pytest.mark.parametrize("structure", [{"real_zeros": 2, "real_poles": 2}, {"complex_zeros": 1, "complex_poles": 1},
                                       {"lead_lag": 2}, {}])
def test_proper_prefilter_structures_load(tmp_path, structure):
    cfg = tmp_path / "ok.toml"
    cfg.write_text(config_text("paper", {"design.tune.prefilter": structure}))
    assert load_study(str(cfg)).problem.tune["prefilter"] == structure


def test_textbook_problem_prefilter_refused_by_the_qft_loader(tmp_path):
    """The QFT library's own loader (``qftjax.config.load_config``) refuses it the same way."""
    from qftjax.config import load_config
    cfg = tmp_path / "tb.toml"
    cfg.write_text(config_text("textbook_integrator", {"design.tune.prefilter": {"real_zeros": 2}}))
    with pytest.raises(QFTInputError) as e:
        load_config(str(cfg))
    assert e.value.field == "design.tune.prefilter" and "proper" in e.value.allowed


@pytest.mark.parametrize("command,edits,field", [
    ("tune", {"tuning.train_plants": 10 ** 9}, "tuning.train_plants"),
    ("design", None, "plant"),
])
def test_cli_subprocess_exit_2_one_line_nothing_written(tmp_path, command, edits, field):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(QFT_ONLY if edits is None else config_text("paper", edits))
    out = tmp_path / "runs" / "result"
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "QFTJAX_MEMORY_BUDGET_GB": BUDGET_GB}
    r = subprocess.run([sys.executable, "-m", "experiments.cli", command, "--config", str(cfg), "--out", str(out)],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 2, r.stderr[-2000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert lines[0].startswith(f"qftjax {command}: error: {cfg}: {field}: got "), lines[0]
    assert not (tmp_path / "runs").exists()
