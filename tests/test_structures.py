"""Structures: reparameterisation round trips, factor evaluation vs coefficients, bad input."""
import jax.numpy as jnp
import numpy as np
import pytest

from qftjax.errors import QFTInputError
from qftjax.linear.tf import TransferFunction
from optimize.structures import PAPER_CONTROLLER, Structure


def test_paper_form_matches_hand_design():
    th = PAPER_CONTROLLER.from_roots(0.38, [1.0, 1.0])
    num, den = (np.asarray(c) for c in PAPER_CONTROLLER.coefficients(th))
    np.testing.assert_allclose(num, [0.38, 0.76, 0.38], rtol=1e-12)
    np.testing.assert_allclose(den, [1.0, 0.0], atol=1e-15)
    assert PAPER_CONTROLLER.relative_degree == -1
    assert float(PAPER_CONTROLLER.hf_gain(th)) == pytest.approx(0.38, rel=1e-12)


@pytest.mark.parametrize("st", [Structure(1, 2, 1, 1, 1), Structure(0, 1, 0, 0, 1, 1, 1, proper=True),
                                Structure(2, 2, 0, 1, 0, proper=True), Structure(0, 1, 2, 0, 1, kind="prefilter")])
def test_freqresp_matches_coefficients_and_is_lhp(st):
    rng = np.random.default_rng(1)
    th = rng.normal(0, 1.0, st.n_params)
    w = np.logspace(-2, 3, 50)
    tf = st.to_tf(th)
    np.testing.assert_allclose(np.asarray(st.freqresp(th, w)), np.asarray(tf.freqresp(w)), rtol=1e-9)
    nz = np.asarray(tf.zeros()).ravel()
    p = np.asarray(tf.poles()).ravel()
    assert np.all(nz.real < 0)
    assert np.all(p[np.abs(p) > 1e-12].real < 0)
    if st.proper or st.kind == "prefilter":
        assert tf.is_proper()
    if st.kind == "prefilter":
        assert float(np.abs(np.asarray(tf.dc_gain()))) == pytest.approx(1.0, rel=1e-12)


def test_from_coefficients_round_trip():
    st = Structure(1, 1, 1, 1, 0)
    ref = TransferFunction(np.polymul([2.0], np.polymul([1, 3.0], [1, 0.8, 4.0])), np.polymul([1, 0], [1, 20.0]))
    th = st.from_coefficients(ref.num, ref.den)
    num, den = st.coefficients(th)
    np.testing.assert_allclose(np.asarray(num), np.asarray(ref.num), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(den), np.asarray(ref.den), rtol=1e-9, atol=1e-12)


def test_bad_input():
    with pytest.raises(QFTInputError):
        Structure.from_dict({"integrators": 1, "zeroes": 2})
    with pytest.raises(QFTInputError):
        Structure.from_dict({"real_zeros": -1})
    with pytest.raises(QFTInputError):
        Structure(0, 2, 1, kind="prefilter")
    with pytest.raises(QFTInputError):
        PAPER_CONTROLLER.from_coefficients([1.0, -1.0], [1.0, 0.0])  # RHP zero, wrong count
    s = Structure.from_dict({"integrators": 1, "real_zeros": 2, "proper": True})
    assert s.n_extra_poles == 1 and s.relative_degree == 0
