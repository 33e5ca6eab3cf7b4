"""The joint tuning's projection onto the QFT-bound-feasible set (optimize.joint.qft.QFTConstraint.project)
against closed-form and brute-force projections on synthetic constraint sets."""
from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
import pytest

from optimize.joint.qft import QFTConstraint


@dataclass(frozen=True)
class _Problem:
    fn: object
    data: tuple = ()

    def constraint_fn(self):
        return self.fn


def _constraint(fn, m: int, n: int, extra=0.0, lo=-12.0, hi=12.0) -> QFTConstraint:
    return QFTConstraint(_Problem(fn), np.zeros(m), np.full(m, extra), np.full(n, lo), np.full(n, hi))


def _disk(th, data):          # one constraint: 1 - |θ|² ≥ 0 (units: "dB")
    return jnp.atleast_1d(1.0 - jnp.sum(th ** 2))


def test_projection_onto_a_disk_is_the_radial_point():
    con = _constraint(_disk, 1, 3)
    for target in ([2.0, 0.0, 0.0], [0.3, -1.2, 0.9], [-3.0, 4.0, 1.0]):
        y = np.asarray(target)
        x, rec = con.project(y, np.zeros(3))
        np.testing.assert_allclose(x, y / np.linalg.norm(y), atol=1e-6)
        assert rec["method"] == "slsqp" and con.min_margin_db(x) >= 0.0


def test_feasible_target_is_returned_unchanged_and_fixed_entries_stay():
    con = _constraint(_disk, 1, 3)
    y = np.array([0.2, -0.1, 0.3])
    x, rec = con.project(y, np.zeros(3))
    assert np.array_equal(x, y) and rec["method"] == "none"
    # only the last two entries free: the first stays at the feasible point's value
    x, _ = con.project(np.array([5.0, 3.0, 4.0]), np.array([0.6, 0.0, 0.0]), free=[False, True, True])
    assert x[0] == 0.6
    r = np.sqrt(1 - 0.6 ** 2)
    np.testing.assert_allclose(x[1:], r * np.array([3.0, 4.0]) / 5.0, atol=1e-6)


def test_extra_margin_is_kept_and_reported_as_margin_above_the_requirement():
    con = _constraint(_disk, 1, 2, extra=0.19)           # asks 1 - |θ|² ≥ 0.19: |θ| ≤ 0.9
    x, _ = con.project(np.array([3.0, 0.0]), np.zeros(2))
    np.testing.assert_allclose(x, [0.9, 0.0], atol=1e-6)
    assert con.min_margin_db(x) == pytest.approx(0.19, abs=1e-6)


def _two_disks(th, data):     # nonconvex: the union is not expressible, so an intersection of two
    c1 = 1.0 - jnp.sum((th - jnp.array([0.5, 0.0])) ** 2)        # overlapping disks (lens)
    c2 = 1.0 - jnp.sum((th + jnp.array([0.5, 0.0])) ** 2)
    return jnp.stack([c1, c2])


def test_projection_onto_a_lens_matches_brute_force():
    con = _constraint(_two_disks, 2, 2)
    g = np.linspace(-1.6, 1.6, 1601)
    X, Y = np.meshgrid(g, g)
    feas = ((X - 0.5) ** 2 + Y ** 2 <= 1.0) & ((X + 0.5) ** 2 + Y ** 2 <= 1.0)
    pts = np.stack([X[feas], Y[feas]], -1)
    rng = np.random.default_rng(3)
    for _ in range(6):
        y = rng.uniform(-2.5, 2.5, 2)
        x, _ = con.project(y, np.zeros(2))
        best = pts[np.argmin(np.sum((pts - y) ** 2, -1))]
        assert np.min(np.asarray(_two_disks(jnp.asarray(x), ()))) >= 0.0
        assert np.linalg.norm(x - y) <= np.linalg.norm(best - y) + 2.5e-3     # grid step 2e-3


def test_box_bounds_are_respected():
    con = _constraint(_disk, 1, 2, lo=-0.2, hi=0.5)
    x, _ = con.project(np.array([3.0, -3.0]), np.zeros(2))
    np.testing.assert_allclose(x, [0.5, -0.2], atol=1e-9)
