"""qftjax sweep: argument parsing, key setting, bad input (exit 2), and (slow) an end-to-end sweep."""
import csv
import json

import numpy as np
import pytest

from _plots import assert_png_drawn, capture_saved_figures
from qftjax.errors import QFTInputError
from experiments.commands.sweep import parse_vary, set_key


def test_parse_vary_and_set_key():
    k, v = parse_vary("plant.parameters.k.range.1=20:40:3")
    assert k == "plant.parameters.k.range.1"
    np.testing.assert_allclose(v, [20, 30, 40])
    raw = {"plant": {"parameters": {"k": {"nominal": 6.0, "range": [1.0, 40.0]}}}, "design": {"tune": {"real_poles": 2}}}
    set_key(raw, k, 30.0)
    set_key(raw, "design.tune.real_poles", 1.0)
    assert raw["plant"]["parameters"]["k"]["range"] == [1.0, 30.0]
    assert raw["design"]["tune"]["real_poles"] == 1 and isinstance(raw["design"]["tune"]["real_poles"], int)
    for bad in ("nokey", "a=1:2", "a=1:2:x", "a=1:2:0"):
        with pytest.raises(QFTInputError):
            parse_vary(bad)
    with pytest.raises(QFTInputError):
        set_key(raw, "plant.parameters.mass.range.0", 1.0)
    with pytest.raises(QFTInputError):
        set_key(raw, "plant.parameters.k.range.5", 1.0)


def test_cli_bad_key_exits_2(tmp_path):
    from experiments.cli import main
    rc = main(["sweep", "--config", "textbook_wide_gain", "--vary", "plant.parameters.nothere=1:2:2",
               "--out", str(tmp_path / "o")])
    assert rc == 2
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_sweep_end_to_end(tmp_path, monkeypatch):
    from experiments.cli import main
    from experiments.commands.sweep import FIGURES
    out = tmp_path / "sw"
    figs = capture_saved_figures(monkeypatch)
    key = "plant.parameters.k.range.1"
    rc = main(["sweep", "--config", "textbook_wide_gain", "--vary", f"{key}=20:40:2",
               "--out", str(out), "--no-progress"])
    assert rc == 0
    data = json.loads((out / "sweep.json").read_text())
    assert len(data["rows"]) == 2 and [r[key] for r in data["rows"]] == [20.0, 40.0]
    with open(out / "sweep.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert [float(r["hf_gain"]) for r in table] == [r["hf_gain"] for r in data["rows"]]
    # one plot per figure, read back (not blank), plotting the JSON's numbers against the varied key
    for name in FIGURES:
        assert_png_drawn(out / f"{name}.png")
        ax, = figs[f"{name}.png"].axes
        curve = ax.get_lines()[0]
        np.testing.assert_array_equal(curve.get_xdata(), [20.0, 40.0])
        np.testing.assert_array_equal(curve.get_ydata(),
                                      [np.nan if r[name] is None else r[name] for r in data["rows"]])
        assert ax.get_ylabel() == name and ax.get_xlabel() == key
    # the wider gain range cannot need a lower HF gain than the narrower one (verified variants)
    rows = [r for r in data["rows"] if r["passed"]]
    if len(rows) == 2:
        assert rows[1]["hf_gain"] >= rows[0]["hf_gain"] * 0.9
