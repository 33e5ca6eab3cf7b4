"""The qftjax command: design outputs, config listing, bad input (exit 2, nothing written)."""
import json

import numpy as np
import pytest

from _plots import assert_png_drawn, capture_saved_figures, line
from experiments.cli import main
from sims.study import load_study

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


def test_design_writes_all_outputs(tmp_path, monkeypatch):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    out = tmp_path / "out"
    figs = capture_saved_figures(monkeypatch)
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
    assert d["plots"] == ["nichols.png", "bounds.png", "bode_envelopes.png"]     # no tracking spec: no step plot
    for name in d["plots"]:
        assert_png_drawn(out / name)
    _check_design_figures(figs, b, d["controller"], samples=load_study(str(cfg)).problem.template_samples())


def _check_design_figures(figs, bounds_json, controller, samples):
    """The saved figures plot the command's numbers: the Nichols chart's bound curves are
    bounds.json's composite bounds and its nominal loop is C(jw) P0(jw) (python-control); the
    Bode envelope spans |T| = |L/(1 + L)| over the template plants (python-control)."""
    import control
    from qftjax.verify import dense_grid
    C = control.tf(controller["num"], controller["den"])
    plants = [control.tf([k], [tau, 1.0, 0.0, 0.0]) for k, tau in zip(samples["k"], samples["tau"])]
    # Nichols chart: one set of axes; one bound curve per design frequency; the nominal loop
    ax, = figs["nichols.png"].axes
    phases = np.asarray(bounds_json["phases_deg"])
    for f in bounds_json["frequencies"]:
        ln = line(ax, f"B({f['omega_rad_s']:g} rad/s)")
        np.testing.assert_array_equal(ln.get_xdata(), phases)
        np.testing.assert_allclose(ln.get_ydata(), np.array(f["composite"]["lo_db"], float), atol=1e-6)
    w = np.logspace(np.log10(0.5) - 1, np.log10(50.0) + 1, 600)
    L0 = (C * plants[0])(1j * w)                          # samples[0] is the nominal plant
    ln = line(ax, "nominal L0")
    np.testing.assert_allclose(ln.get_ydata(), 20 * np.log10(np.abs(L0)), rtol=1e-9, atol=1e-9)
    dphase = (np.asarray(ln.get_xdata()) - np.degrees(np.angle(L0)) + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(dphase, 0.0, atol=1e-6)
    # Bode envelopes: one set of axes, the band of |T| (template plants) and of |F T|
    ax, = figs["bode_envelopes.png"].axes
    assert [t.get_text() for t in ax.get_legend().get_texts()] == [
        "|T| without prefilter (all plants)", "|F T| with prefilter (all plants)"]
    wd = dense_grid([0.5, 2, 10, 50], 300)
    T_db = np.array([20 * np.log10(np.abs(control.feedback(C * P, 1)(1j * wd))) for P in plants])
    band = ax.collections[0].get_paths()[0].vertices           # fill_between: the upper edge, then the lower
    inside = (band[:, 0] >= wd[0]) & (band[:, 0] <= wd[-1])
    assert np.max(band[inside, 1]) == pytest.approx(T_db.max(), abs=1e-9)
    assert np.min(band[inside, 1]) == pytest.approx(T_db.min(), abs=1e-9)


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
