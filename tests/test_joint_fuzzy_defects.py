"""The three fuzzy-surface defects of issue 12: centre-of-sums inference label, bisector on a
zero-area stretch (midpoint, odd-symmetric surface), y-axis CSV labelled u_y and roll = -u_y."""
from __future__ import annotations

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.cli import main
from qftjax.fuzzy import bisector, make_controller

EVEN = jnp.asarray([-1.0, -0.5, 0.0, 0.5, 1.0])


@pytest.mark.parametrize("levels, lo, hi", [([1.0, 0, 0, 0, 1.0], -0.5, 0.5),
                                            ([0.3, 0, 0, 0, 0.3], -0.5, 0.5),
                                            ([0.0, 0.7, 0, 0.7, 0.0], -0.5 + 0.7 * 0.5, 0.5 - 0.7 * 0.5)])
def test_bisector_takes_midpoint_of_zero_area_stretch(levels, lo, hi):
    # symmetric set, zero between lo and hi (independent reference: every point there halves it)
    v = float(bisector(EVEN, jnp.asarray(levels)))
    assert abs(v - 0.5 * (lo + hi)) < 1e-7      # (sqrt-sensitive where mu -> 0; the old code was off by the half-stretch)


def test_bisector_asymmetric_zero_stretch_midpoint():
    # NB clipped at 1 (area on [-1.5?]): universe [-1, 1]; NB area = 0.5 + 0.5*0.5 = 0.75 on
    # [-1, -0.5]; PB area at 0.75 level... choose levels so both halves are equal by brute force
    bp = EVEN
    levels = jnp.asarray([1.0, 0, 0, 0, 1.0])
    x = np.linspace(-1, 1, 200001)
    mu = np.maximum(np.minimum(1.0, np.clip((-0.5 - x) / 0.5, 0, 1) + (x <= -1)),
                    np.clip((x - 0.5) / 0.5, 0, 1))
    cum = np.concatenate([[0], np.cumsum((mu[1:] + mu[:-1]) / 2 * np.diff(x))])
    half = cum[-1] / 2
    zone = x[np.abs(cum - half) < 1e-9 * cum[-1]]
    assert abs(float(bisector(bp, levels)) - 0.5 * (zone.min() + zone.max())) < 1e-4


def test_bisector_surface_odd_symmetric():
    # odd rule table (sign of the error, else of the rate) with NB / ZR / PB consequents only:
    # for a small positive error and a negative rate NB and PB fire without ZR, so the set is
    # zero in between (the old code returned an end of that stretch: asymmetry 1.0)
    rules = tuple(tuple(2 * int(np.sign(i)) if i else 2 * int(np.sign(j)) for j in range(-2, 3))
                  for i in range(-2, 3))
    c = make_controller(defuzz="bisector", rules=rules)
    e = np.linspace(-1.3, 1.3, 53)
    E, R = np.meshgrid(e, e, indexing="ij")
    f = jax.jit(jax.vmap(c.__call__))
    u = np.asarray(f(jnp.asarray(E.ravel()), jnp.asarray(R.ravel())))
    um = np.asarray(f(jnp.asarray(-E.ravel()), jnp.asarray(-R.ravel())))
    np.testing.assert_allclose(u, -um, atol=1e-7)


CFG = """
[fuzzy.x]
defuzz = "centre_of_sums"
[fuzzy.y]
defuzz = "bisector"
"""


def test_surface_export_labels(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(CFG)
    out = tmp_path / "out"
    assert main(["fuzzy-surface", "--config", str(p), "--out", str(out), "--points", "5"]) == 0
    dx = json.loads((out / "fuzzy_x.json").read_text())
    assert "sum aggregation" in dx["inference"] and "max aggregation" not in dx["inference"]
    dy = json.loads((out / "fuzzy_y.json").read_text())
    assert "max aggregation" in dy["inference"]
    with open(out / "fuzzy_y_surface.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["error_m", "rate_m_s", "u_y_deg", "roll_command_deg"]
    data = np.array(rows[1:], float)
    np.testing.assert_array_equal(data[:, 3], -data[:, 2])
    with open(out / "fuzzy_x_surface.csv") as fh:
        assert next(csv.reader(fh)) == ["error_m", "rate_m_s", "output_deg"]
