"""The shared kernels (qftjax.linear.kernels) against independent references (scipy, numpy),
run with xp=numpy and xp=jax.numpy (equal to each other, and under jax.jit), the prewarp
convention, and the rule that each discrete-time kernel is defined exactly once."""
import ast
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from qftjax.errors import QFTInputError
from qftjax.linear import closed_loop, kernels as K
from qftjax.loop import SampledLoop

XPS = [pytest.param(np, id="numpy"), pytest.param(jnp, id="jax")]
RNG = np.random.default_rng(0)
A3 = RNG.normal(size=(4, 3))                       # a batch of 4 cubics
B2 = RNG.normal(size=(4, 3))                       # and 4 quadratics
NUM = np.array([2.0, 3.0, 1.5])
DEN = np.array([1.0, 4.0, 6.0, 2.5])               # stable, proper: (2s²+3s+1.5)/(s³+4s²+6s+2.5)
DT = 1.0 / 400.0


def _close(a, b, rtol, atol=0.0):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=rtol, atol=atol)


# ----------------------------------------------------------------------------- polynomials
@pytest.mark.parametrize("xp", XPS)
def test_polynomials_match_numpy(xp):
    a, b = xp.asarray(A3), xp.asarray(B2[:, :2])
    prod = K.polymul(a, b, xp)
    ref = np.stack([np.polymul(A3[i], B2[i, :2]) for i in range(4)])
    _close(prod, ref, 1e-14, 1e-14)
    _close(K.polyadd(a, b, xp), np.stack([np.polyadd(A3[i], B2[i, :2]) for i in range(4)]), 1e-15, 1e-15)
    x = xp.asarray(np.array([0.3 + 1j, -2.0 + 0.5j]))
    _close(K.polyval(a[:, None, :], x, xp), np.stack([np.polyval(A3[i], np.asarray(x)) for i in range(4)]), 1e-13)
    q, r = K.polydiv(xp.asarray(NUM), xp.asarray([2.0, 1.0]), xp)
    qr, rr = np.polydiv(NUM, [2.0, 1.0])
    _close(q, qr, 1e-14)
    _close(r, rr, 1e-14)
    _close(K.polypow(xp.asarray([1.0, 2.0]), 3, xp), [1.0, 6.0, 12.0, 8.0], 1e-15)


@pytest.mark.parametrize("xp", XPS)
def test_roots_charpoly_companion(xp):
    r = np.sort_complex(np.asarray(K.roots(xp.asarray(DEN), xp)))
    _close(r, np.sort_complex(np.roots(DEN)), 1e-12)
    M = RNG.normal(size=(3, 4, 4))
    _close(K.charpoly(xp.asarray(M), xp), np.stack([np.poly(m) for m in M]), 1e-11, 1e-12)
    A, B, C, D = K.companion(xp.asarray(NUM), xp.asarray(DEN), xp)
    n_ref, d_ref = scipy.signal.ss2tf(np.asarray(A), np.asarray(B), np.asarray(C), np.asarray(D)[None, None])
    _close(np.ravel(n_ref)[1:], NUM / DEN[0], 1e-12, 1e-14)
    _close(d_ref, DEN / DEN[0], 1e-12)
    assert np.asarray(K.trim(np.array([[0.0, 0.0, 1.0], [0.0, 2.0, 3.0]]))).shape == (2, 2)
    with pytest.raises(QFTInputError, match="proper"):
        K.companion(xp.asarray([1.0, 0.0, 0.0]), xp.asarray([1.0, 1.0]), xp)


def test_roots_numpy_fallback_for_zero_leading_coefficients():
    c = np.array([[0.0, 1.0, -3.0], [1.0, -3.0, 2.0]])   # 2nd row: (x-1)(x-2); 1st: x-3 padded
    r = K.roots(c, np)
    assert r.shape == (2, 2)
    _close(np.sort(r[1].real), [1.0, 2.0], 1e-12)
    _close(r[0, 0].real, 3.0, 1e-12)


# ----------------------------------------------------------------------------- expm and ZOH
@pytest.mark.parametrize("xp", XPS)
def test_expm_matches_scipy(xp):
    Ms = np.stack([RNG.normal(size=(4, 4)) * s for s in (1e-3, 0.3, 3.0, 40.0)])
    got = np.asarray(K.expm(xp.asarray(Ms), xp))
    for g, m in zip(got, Ms):
        ref = scipy.linalg.expm(m)
        _close(g, ref, 1e-10, 1e-12 * np.abs(ref).max())
    _close(K.expm(xp.asarray(Ms[1]), xp), scipy.linalg.expm(Ms[1]), 1e-12, 1e-14)   # unbatched


@pytest.mark.parametrize("xp", XPS)
def test_zoh_matches_scipy_cont2discrete(xp):
    nz, dz = K.zoh(xp.asarray(NUM), xp.asarray(DEN), DT, xp)
    nr, dr, _ = scipy.signal.cont2discrete((NUM, DEN), DT, "zoh")
    _close(dz, dr, 1e-12)
    _close(nz, np.ravel(nr), 1e-9, 1e-15)
    w = np.array([0.5, 5.0, 50.0, 500.0])
    H = K.zoh_freqresp(xp.asarray(NUM), xp.asarray(DEN), xp.asarray(w), DT, 2, xp)
    # reference: scipy's ZOH state space (scipy expm), resolvent evaluated directly (the
    # polynomial form loses digits near z = 1)
    Ad, Bd, Cd, Dd, _ = scipy.signal.cont2discrete(scipy.signal.tf2ss(NUM, DEN), DT, "zoh")
    z = np.exp(1j * w * DT)
    Href = np.array([(Cd @ np.linalg.solve(zk * np.eye(3) - Ad, Bd) + Dd)[0, 0] for zk in z])
    _close(H, Href * z ** -2, 1e-11)


def test_d2c_zoh_inverts_zoh():
    nz, dz = K.zoh(NUM, DEN, DT, np)
    nc, dc = K.d2c_zoh(nz, dz, DT)
    _close(dc, DEN / DEN[0], 1e-7)
    _close(nc, NUM / DEN[0], 1e-7)


# ----------------------------------------------------------------------------- Tustin
@pytest.mark.parametrize("xp", XPS)
@pytest.mark.parametrize("prewarp", [None, 30.0])
def test_tustin_matches_scipy_bilinear(xp, prewarp):
    nz, dz = K.tustin(xp.asarray(NUM), xp.asarray(DEN), DT, prewarp, xp=xp)
    fs = 1.0 / DT
    if prewarp is None:
        nr, dr = scipy.signal.bilinear(NUM, DEN, fs)
    else:   # scipy's prewarp convention: fs' such that 2 fs' = w/tan(w T/2)
        nr, dr = scipy.signal.bilinear(NUM, DEN, prewarp / np.tan(prewarp * DT / 2) / 2)
    _close(dz, dr / dr[0], 1e-12)
    _close(nz, np.concatenate([np.zeros(dr.size - nr.size), nr]) / dr[0], 1e-11, 1e-15)
    if prewarp is not None:   # exact at the prewarp frequency
        z = np.exp(1j * prewarp * DT)
        _close(np.polyval(np.asarray(nz), z) / np.polyval(np.asarray(dz), z),
               np.polyval(NUM, 1j * prewarp) / np.polyval(DEN, 1j * prewarp), 1e-10)
    nb, db = K.bilinear(nz, dz, K.tustin_constant(DT, prewarp), inverse=True, xp=xp)   # round trip
    nb, db = K.trim(nb), K.trim(db)
    # the inverse map scales the coefficient of s^k by (2/T)^k: rounding of the z-domain
    # coefficients (eps) comes back amplified by up to (2/T)^n for an n-th order system
    rt = 10 * np.finfo(float).eps * (2 / DT) ** (len(DEN) - 1)
    _close(np.asarray(db) / np.asarray(db)[0], DEN / DEN[0], rt)
    _close(np.asarray(nb)[-3:] / np.asarray(db)[0], NUM / DEN[0], rt, 1e-10)


def test_derivative_filter_modes_match_direct_algebra():
    num, den, wf = np.array([0.38, 0.76, 0.38]), np.array([1.0, 0.0]), 2 * np.pi * 20.0
    s = 1j * np.array([0.3, 3.0, 30.0, 300.0])
    C = np.polyval(num, s) / np.polyval(den, s)
    F = wf / (s + wf)
    for mode, ref in (("error", C * F), ("derivative", 0.76 + 0.38 / s + 0.38 * s * F)):
        for xp in (np, jnp):
            n, d = K.derivative_filter(xp.asarray(num), xp.asarray(den), wf, mode, xp)
            _close(np.polyval(np.asarray(n), s) / np.polyval(np.asarray(d), s), ref, 1e-12)


# ----------------------------------------------------------------------------- NumPy == JAX, jit
def test_numpy_and_jax_paths_agree_and_jit():
    x = np.array([0.2j, 2.0j, 20.0j])

    def all_kernels(xp, num, den, c):
        nz, dz = K.zoh(num, den, DT, xp)
        tn, td = K.bilinear(num, den, c, False, xp)
        q, r = K.polydiv(K.polymul(num, num, xp), den, xp)
        return (nz, dz, tn, td, q, r, K.expm(xp.stack([den[:3] * 0 + 1.0, den[1:], den[:3]]) * 0.1, xp),
                K.polyval(den, xp.asarray(x), xp), K.charpoly(K.companion(num, den, xp)[0], xp),
                closed_loop.magnitude_db("input_disturbance", K.polyval(num, xp.asarray(x), xp),
                                         P=xp.asarray(x) + 1.0, xp=xp))
    c = K.tustin_constant(DT, 30.0)
    ref = all_kernels(np, NUM, DEN, c)
    eager = all_kernels(jnp, jnp.asarray(NUM), jnp.asarray(DEN), jnp.asarray(c))
    jitted = jax.jit(lambda n, d, cc: all_kernels(jnp, n, d, cc))(jnp.asarray(NUM), jnp.asarray(DEN), jnp.asarray(c))
    for r, e, j in zip(ref, eager, jitted):
        _close(e, r, 1e-12, 1e-14)
        _close(j, r, 1e-12, 1e-14)
    # the prewarped Tustin constant may be traced (the flown controller's pytree leaf)
    traced = jax.jit(lambda w: K.tustin(jnp.asarray(NUM), jnp.asarray(DEN), DT, w, xp=jnp))(jnp.asarray(30.0))
    _close(traced[1], K.tustin(NUM, DEN, DT, 30.0, xp=np)[1], 1e-12)
    g = jax.grad(lambda a: jnp.sum(K.expm(a * jnp.eye(3) + 0.1, jnp)))(1.0)   # differentiable
    assert np.isfinite(float(g))


def test_closed_loop_functions():
    L = np.array([[2.0 + 1j, -0.3 + 0.2j]])
    P, G, F = np.array([[0.5j, 1.0]]), np.array([3.0, 1 - 1j]), np.array([0.9, 1.1])
    S = 1 / (1 + L)
    for kind, ref in (("stability", L * S), ("output_disturbance", S), ("input_disturbance", P * S),
                      ("control_effort", G * S), ("tracking", F * L * S)):
        _close(closed_loop.magnitude(kind, L, P, G, F if kind == "tracking" else None), np.abs(ref), 1e-14)
        _close(closed_loop.magnitude_db(kind, jnp.asarray(L), jnp.asarray(P), jnp.asarray(G),
                                        jnp.asarray(F) if kind == "tracking" else None), 20 * np.log10(np.abs(ref)), 1e-12)


# ----------------------------------------------------------------------------- prewarp convention
def test_prewarp_convention():
    assert K.tustin_constant(DT, None) == 2.0 / DT
    _close(K.tustin_constant(DT, 30.0), 30.0 / np.tan(30.0 * DT / 2), 1e-15)
    for bad in (0.0, -5.0, np.pi / DT, 1e4, float("nan")):
        with pytest.raises(QFTInputError, match="loop.prewarp_rad_s"):
            K.tustin_constant(DT, bad)
        with pytest.raises(QFTInputError, match="loop.prewarp_rad_s"):
            SampledLoop(400.0, prewarp_rad_s=bad)
    with pytest.raises(QFTInputError, match="attitude.prewarp_rad_s"):
        K.tustin(NUM, DEN, DT, 0.0, "attitude.prewarp_rad_s")
    from qftjax.linear.tf import tf
    with pytest.raises(QFTInputError, match="prewarp_rad_s"):
        tf(NUM, DEN).c2d(DT, "tustin", prewarp_rad_s=0.0)
    from sims.controllers.qft_attitude import QFTAttitudeController
    assert QFTAttitudeController.from_design().prewarp_rad_s is None
    with pytest.raises(QFTInputError, match="attitude.prewarp_rad_s"):
        QFTAttitudeController.from_design(prewarp_rad_s=0.0)
    _close(SampledLoop(400.0, prewarp_rad_s=None).warp(np.array([10.0])), 800.0 * np.tan(10.0 * DT / 2), 1e-15)


# ----------------------------------------------------------------------------- one definition each
KERNEL_NAMES = ("tustin", "bilinear", "zoh", "expm", "charpoly", "polymul", "polyadd", "polydiv", "divmod",
                "horner", "polyval", "companion", "ss2tf", "polypow", "derivative_filter")
ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_each_discrete_time_kernel_is_defined_once():
    """Functions named like a kernel (any def whose name contains one of KERNEL_NAMES, e.g.
    ``_bilinear_np``, ``zoh_freqresp_np``, ``expm_taylor``) exist only in qftjax/linear/kernels.py."""
    home = ROOT / "qftjax" / "linear" / "kernels.py"
    # the TransferFunction-level wrapper of the realisation: allowed, it must call the kernel
    wrappers = {("qftjax/linear/realisation.py", "with_derivative_filter"): "derivative_filter"}
    offenders, found = [], set()
    for top in ("qftjax", "sims", "optimize", "experiments"):
        for path in sorted((ROOT / top).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)) and hasattr(node, "name"):
                    hit = [k for k in KERNEL_NAMES if k in node.name.lower()]
                    rel = str(path.relative_to(ROOT))
                    if hit and path != home:
                        calls = {getattr(c.func, "attr", getattr(c.func, "id", None)) for c in ast.walk(node)
                                 if isinstance(c, ast.Call)}
                        if wrappers.get((rel, node.name)) not in calls:
                            offenders.append(f"{rel}:{node.lineno} {node.name}")
                    if hit and path == home:
                        found.update(hit)
    assert not offenders, "kernel-like functions outside qftjax/linear/kernels.py:\n" + "\n".join(offenders)
    assert {"tustin", "bilinear", "zoh", "expm", "charpoly", "polymul", "polyadd", "polyval", "companion"} <= found
