"""``qftjax fuzzy-surface``: files, contents, and bad input -> exit 2 with no output directory."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from _plots import assert_png_drawn, capture_saved_figures
from experiments.cli import main
from sims.controllers.fuzzy_position import FuzzyPositionConfig

CONFIG = """
[vehicle]
mass = { nominal = 1.6, range = [1.5, 1.7] }

[fuzzy]
yaw_p = 0.0

[fuzzy.x]
error_range_m = 3.0
output_range_deg = [-12.0, 12.0]
error_breakpoints = [-1.0, -0.4, 0.0, 0.4, 1.0]

[fuzzy.y]
defuzz = "bisector"

[fuzzy.z]
output_range_hover = [0.75, 1.25]
"""


def test_fuzzy_surface_writes_definitions_grid_and_plots(tmp_path, monkeypatch):
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(CONFIG)
    out = tmp_path / "out"
    figs = capture_saved_figures(monkeypatch)
    assert main(["fuzzy-surface", "--config", str(cfg_path), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["config.json"] + [f"fuzzy_{a}{s}" for a in "xyz" for s in (".json", "_surface.csv", "_surface.png")])
    assert json.loads((out / "config.json").read_text())["mass_kg_thrust_universe"] == 1.6
    for axis in "xyz":
        assert set(json.loads((out / f"fuzzy_{axis}.json").read_text())) >= {"rules", "error", "output"}
        with open(out / f"fuzzy_{axis}_surface.csv") as fh:
            surf = np.array(list(csv.reader(fh))[1:], float)
        assert surf.shape[0] == 101 * 101
        # the plot: read back, not blank; the figure drew this surface (3-D surface, contour map
        # and its colour bar; the contour map's data range is the CSV's output range)
        assert_png_drawn(out / f"fuzzy_{axis}_surface.png")
        fig = figs[f"fuzzy_{axis}_surface.png"]
        assert len(fig.axes) == 3 and fig.axes[0].name == "3d"
        cs = fig.axes[1].collections[0]
        assert (cs.zmin, cs.zmax) == pytest.approx((surf[:, 2].min(), surf[:, 2].max()), rel=1e-9, abs=1e-9)

    dx = json.loads((out / "fuzzy_x.json").read_text())
    assert dx["rules"]["labels"][2][4] == "PS"            # error ZR, rate PB -> PS
    np.testing.assert_allclose(dx["error"]["breakpoints"], [-3.0, -1.2, 0.0, 1.2, 3.0], atol=1e-12)
    np.testing.assert_allclose(dx["output"]["universe"], [-12.0, 12.0], atol=1e-12)
    assert dx["error"]["membership_functions"]["NB"]["vertices"][0] is None   # open shoulder
    dz = json.loads((out / "fuzzy_z.json").read_text())
    mg = 1.6 * 9.80665                                     # [vehicle] nominal mass is used
    assert math.isclose(dz["output"]["universe"][0], 0.75 * mg)
    assert json.loads((out / "fuzzy_y.json").read_text())["defuzz"] == "bisector"

    with open(out / "fuzzy_x_surface.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["error_m", "rate_m_s", "output_deg"] and len(rows) == 1 + 101 * 101
    data = np.array(rows[1:], float)
    assert data[0, 0] == -3.0 and data[-1, 0] == 3.0 and data[0, 1] == -2.0 and data[-1, 1] == 2.0
    ctrl = FuzzyPositionConfig.from_dict({"x": {"error_range_m": 3.0, "output_range_deg": [-12, 12],
                                                "error_breakpoints": [-1, -0.4, 0, 0.4, 1]}}).build()
    for k in (0, 777, 5100, 10200):
        e, r, u = data[k]
        assert math.isclose(u, math.degrees(float(ctrl.x(e, r))), rel_tol=0, abs_tol=1e-9)
    assert np.all(np.abs(data[:, 2]) < 12.0)
    # monotone in the error along the zero-rate row (rule table increases with e)
    zero_rate = data[data[:, 1] == 0.0, 2]
    assert np.all(np.diff(zero_rate) >= -1e-12) and zero_rate[-1] > zero_rate[0]


def test_fuzzy_surface_bad_input_exits_2_without_output(tmp_path, capsys):
    out = tmp_path / "out"
    cases = {
        "unknown.toml": "[fuzzy.x]\nerror_rnge_m = 4.0\n",
        "order.toml": "[fuzzy.z]\nrate_breakpoints = [0.0, -1.0, 1.0, 2.0, 3.0]\n",
        "syntax.toml": "[fuzzy.x\n",
    }
    for name, text in cases.items():
        p = tmp_path / name
        p.write_text(text)
        assert main(["fuzzy-surface", "--config", str(p), "--out", str(out)]) == 2, name
        assert not out.exists()
    err = capsys.readouterr().err
    assert "fuzzy.x.error_rnge_m" in err and "fuzzy.z.rate_breakpoints" in err
    assert main(["fuzzy-surface", "--config", str(tmp_path / "missing.toml"), "--out", str(out)]) == 2
    assert main(["fuzzy-surface", "--out", str(out), "--points", "1"]) == 2
    assert not out.exists()
