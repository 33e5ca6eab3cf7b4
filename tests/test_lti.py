"""TransferFunction against scipy.signal and python-control (float64)."""
import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal as sig

from qftjax.errors import QFTInputError
from qftjax.linear.tf import TransferFunction, tf

W = np.logspace(-2, 3, 200)
SYSTEMS = [([2.0, 3.0], [1.0, 4.0, 5.0, 0.0]), ([1.0], [0.03, 1.0, 0.0, 0.0]),
           ([1.0, -2.0, 5.0], [1.0, 3.0, 3.0, 1.0]), ([4.0], [1.0, 0.4, 4.0])]


@pytest.mark.parametrize("num,den", SYSTEMS)
def test_freqresp_matches_scipy_and_control(num, den):
    G = tf(num, den)
    ours = np.asarray(G.freqresp(W))
    _, ref = sig.freqresp((num, den), W)
    np.testing.assert_allclose(ours, ref, rtol=1e-10)
    ref_c = control.tf(num, den)(1j * W)
    np.testing.assert_allclose(ours, ref_c, rtol=1e-10)


def test_discrete_freqresp_matches_scipy():
    # equal lengths: scipy's freqz reads coefficients in powers of z^-1
    Gd = tf([0.1, 0.05, 0.0], [1.0, -1.2, 0.5], dt=0.01)
    w, ref = sig.freqz([0.1, 0.05, 0.0], [1.0, -1.2, 0.5], worN=W * 0.01)
    np.testing.assert_allclose(np.asarray(Gd.freqresp(W)), ref, rtol=1e-10)


@pytest.mark.parametrize("method,sp", [("tustin", "bilinear"), ("zoh", "zoh")])
@pytest.mark.parametrize("num,den", [([2.0, 3.0], [1.0, 4.0, 5.0]), ([1.0], [0.03, 1.0, 0.0, 0.0]), ([1.0, 1.0], [1.0, 2.0])])
def test_c2d_matches_scipy_and_roundtrips(method, sp, num, den):
    dt = 0.0025
    Gd = tf(num, den).c2d(dt, method)
    rn, rd, _ = sig.cont2discrete((num, den), dt, method=sp)
    rn = np.trim_zeros(np.ravel(rn), "f") if method == "zoh" else np.ravel(rn)
    n = np.asarray(Gd.trimmed().num)
    np.testing.assert_allclose(n, rn[-n.size:], rtol=1e-8, atol=1e-13)
    np.testing.assert_allclose(np.asarray(Gd.den), rd, rtol=1e-9, atol=1e-13)
    back = Gd.d2c(method)
    np.testing.assert_allclose(np.asarray(back.freqresp(W[:50])), np.asarray(tf(num, den).freqresp(W[:50])), rtol=1e-5)


def test_prewarped_tustin_is_exact_at_the_prewarp_frequency():
    G = tf([1.0], [1.0, 0.2, 100.0])
    w0, dt = 10.0, 0.01
    Gd = G.c2d(dt, "tustin", prewarp_rad_s=w0)
    np.testing.assert_allclose(np.asarray(Gd.freqresp(np.array([w0]))), np.asarray(G.freqresp(np.array([w0]))), rtol=1e-9)


def test_algebra_poles_zeros_gains():
    G, H = tf([1.0, 2.0], [1.0, 3.0, 0.0]), tf([5.0], [1.0, 10.0])
    s = 1j * W
    np.testing.assert_allclose(np.asarray((G * H)(s)), np.asarray(G(s) * H(s)), rtol=1e-12)
    np.testing.assert_allclose(np.asarray((G + H)(s)), np.asarray(G(s) + H(s)), rtol=1e-12)
    cl = G.feedback(H)
    np.testing.assert_allclose(np.asarray(cl(s)), np.asarray(G(s) / (1 + G(s) * H(s))), rtol=1e-10)
    ref = control.feedback(G.to_control(), H.to_control())
    np.testing.assert_allclose(np.sort_complex(cl.poles()), np.sort_complex(ref.poles()), rtol=1e-9)
    np.testing.assert_allclose(np.sort_complex(G.zeros()), [-2.0])
    assert float(H.dc_gain()) == pytest.approx(0.5)
    assert float(G.hf_gain()) == pytest.approx(1.0) and float((5 * H).hf_gain()) == pytest.approx(25.0)
    assert np.isinf(float(G.dc_gain()))


def test_conversions_roundtrip():
    G = tf([2.0, 3.0], [1.0, 4.0, 5.0])
    for back in (TransferFunction.from_control(G.to_control()), TransferFunction.from_scipy(G.to_scipy())):
        np.testing.assert_allclose(np.asarray(back.freqresp(W)), np.asarray(G.freqresp(W)), rtol=1e-12)
    Gd = G.c2d(0.1)
    assert TransferFunction.from_control(Gd.to_control()).dt == pytest.approx(0.1)


def test_batched_vmap_equals_loop_and_grad_matches_fd():
    ks = jnp.array([1.0, 2.0, 3.5])
    batch = TransferFunction(ks[:, None], jnp.stack([jnp.ones(3), ks, jnp.ones(3)], -1))
    looped = np.stack([np.asarray(tf([k], [1.0, k, 1.0]).freqresp(W)) for k in np.asarray(ks)])
    np.testing.assert_allclose(np.asarray(batch.freqresp(W)), looped, rtol=1e-12)
    vm = jax.vmap(lambda k: TransferFunction(k[None], jnp.stack([1.0, k, 1.0])).freqresp(jnp.asarray(W)))(ks)
    np.testing.assert_allclose(np.asarray(vm), looped, rtol=1e-12)
    f = lambda k: jnp.sum(jnp.abs(TransferFunction(k[None], jnp.stack([1.0, k, 1.0])).c2d(0.01).freqresp(jnp.asarray(W))))
    g = jax.grad(f)(jnp.asarray(2.0))
    h = 1e-6
    fd = (f(jnp.asarray(2.0 + h)) - f(jnp.asarray(2.0 - h))) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=1e-6)


@pytest.mark.parametrize("num,den,match", [([1.0], [0.0, 0.0], "denominator"), ([np.nan], [1.0, 1.0], "finite")])
def test_bad_coefficients(num, den, match):
    with pytest.raises(QFTInputError, match=match):
        tf(num, den)


def test_improper_rejected_where_a_proper_system_is_required():
    with pytest.raises(QFTInputError, match="proper"):
        tf([1.0, 0.0, 0.0], [1.0, 1.0]).c2d(0.01, "zoh")
    with pytest.raises(QFTInputError, match="dt"):
        tf([1.0], [1.0, 1.0]).c2d(-1.0)
