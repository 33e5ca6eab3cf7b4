"""Worst-case plant search: per-plant margins against a NumPy brute force, and one compiled
search shared by plants that differ only in their parameter box (a sweep's members)."""
import numpy as np
import pytest

from qftjax.linear.tf import TransferFunction as TF
from qftjax.plants import UncertainPlant
from qftjax.specs import Spec, Weight
from qftjax.uncertainty import ParameterBox
from optimize import worst_plant_search as wc
from optimize.structures import PAPER_CONTROLLER

W = [0.5, 1, 2, 5, 10, 20]
SPECS = [Spec("stability", Weight(1.3)), Spec("output_disturbance", Weight(TF([1.5, 0], [1, 5])))]


def _plant(k_range, tau_range):
    box = ParameterBox.from_dict({"k": {"nominal": float(np.mean(k_range)), "range": list(k_range)},
                                  "tau": {"nominal": float(np.mean(tau_range)), "range": list(tau_range)}})
    return UncertainPlant.from_expressions(["k"], ["tau", "1", "0", "0"], box)


def _brute_force(theta, k, tau, w):
    """Worst spec margin (dB) of each plant k/(s²(τs+1)) on the grid w, NumPy only."""
    C = PAPER_CONTROLLER.to_tf(theta)
    s = 1j * w
    Cw = np.polyval(np.asarray(C.num, float), s) / np.polyval(np.asarray(C.den, float), s)
    P = k[:, None] / (s[None] ** 2 * (tau[:, None] * s[None] + 1))
    L = Cw[None] * P
    T = np.abs(L / (1 + L))
    S = np.abs(1 / (1 + L))
    Wd = np.abs(1.5 * s / (s + 5))
    m_stab = 20 * np.log10(1.3) - 20 * np.log10(T)
    m_dist = 20 * np.log10(Wd)[None] - 20 * np.log10(S)
    return np.minimum(m_stab.min(-1), m_dist.min(-1))


@pytest.fixture(scope="module")
def theta():
    return np.asarray(PAPER_CONTROLLER.from_roots(0.5, [1.5, 4.0]), float)


def test_margins_match_brute_force_and_plants_share_a_kernel(theta):
    a, b = _plant((28.0, 44.0), (0.02, 0.04)), _plant((10.0, 20.0), (0.03, 0.06))
    ga = wc.make_margin_fn(a, PAPER_CONTROLLER, SPECS, W, None, 120)
    gb = wc.make_margin_fn(b, PAPER_CONTROLLER, SPECS, W, None, 120)
    assert ga.key == gb.key and ga.g is gb.g          # one kernel: the box is not part of it
    rng = np.random.default_rng(0)
    for plant, g in ((a, ga), (b, gb)):
        lo, hi = plant.box.lower, plant.box.upper
        k, tau = rng.uniform(lo[0], hi[0], 40), rng.uniform(lo[1], hi[1], 40)
        got = np.asarray(g({"k": k, "tau": tau}, theta, (None,)))
        np.testing.assert_allclose(got, _brute_force(theta, k, tau, np.asarray(g.grids[0])), atol=1e-9)


def test_search_of_a_second_box_uses_that_box(theta):
    """The compiled search is reused across boxes; what it finds must lie in the box asked for
    and match a dense brute-force grid of that box."""
    a, b = _plant((28.0, 44.0), (0.02, 0.04)), _plant((60.0, 90.0), (0.03, 0.06))
    results = {}
    for name, plant in (("a", a), ("b", b)):
        g = wc.make_margin_fn(plant, PAPER_CONTROLLER, SPECS, W, None, 120)
        n_cached = len(wc._CACHE)
        bad, margins, worst = wc.worst_case_search(plant, g, theta, (None,), n_random=64, seed=1)
        results[name] = (bad, worst, n_cached, len(wc._CACHE))
        k, tau = np.meshgrid(np.linspace(plant.box.lower[0], plant.box.upper[0], 41),
                             np.linspace(plant.box.lower[1], plant.box.upper[1], 41))
        ref = _brute_force(theta, np.ravel(k), np.ravel(tau), np.asarray(g.grids[0])).min()
        results[name] += (ref,)
        assert ref - 0.05 <= worst <= ref + 1e-6         # the grid's worst, found in this box
        for key, v in bad.items():
            i = plant.box.names.index(key)
            assert np.all((v >= plant.box.lower[i] - 1e-12) & (v <= plant.box.upper[i] + 1e-12))
    assert results["b"][2] == results["b"][3]            # no new compiled search for the second box
    assert abs(results["b"][4] - results["a"][4]) > 0.5  # the boxes differ in their worst case
