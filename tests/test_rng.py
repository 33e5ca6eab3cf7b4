"""Counter-based Threefry noise: known-answer vectors, bit-exact against jax.random's Threefry,
and the normals' distribution (scipy KS test) and independence."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from sims.rng import key_words, normals, threefry2x32


@pytest.mark.parametrize("key, count, expected", [
    # Threefry-2x32-20 known-answer vectors (Salmon et al. 2011, Random123; also in JAX's tests)
    ((0x0, 0x0), (0x0, 0x0), (0x6b200159, 0x99ba4efe)),
    ((0xffffffff, 0xffffffff), (0xffffffff, 0xffffffff), (0x1cb996fc, 0xbb002be7)),
    ((0x13198a2e, 0x03707344), (0x243f6a88, 0x85a308d3), (0xc4923a9c, 0x483df7a0)),
])
def test_threefry_known_answers(key, count, expected):
    a, b = threefry2x32(*(np.uint32(v) for v in key + count))
    assert (int(a), int(b)) == expected


def test_threefry_matches_jax_implementation():
    ref_mod = pytest.importorskip("jax._src.random.threefry2x32")
    k = jnp.array([0x9E3779B9, 0x7F4A7C15], jnp.uint32)
    x = jnp.arange(64, dtype=jnp.uint32) * np.uint32(2654435761)
    ref = np.asarray(ref_mod.threefry_2x32(k, x))
    a, b = threefry2x32(k[0], k[1], x[:32], x[32:])
    np.testing.assert_array_equal(np.concatenate([a, b]), ref)


def test_normals_distribution_and_independence():
    kw = key_words(jax.random.key(11))
    z = np.stack(normals(kw, jnp.arange(100_000), 0, 3))          # (3, 100000)
    assert stats.kstest(z.ravel(), "norm").pvalue > 1e-3
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1) < 0.01
    c = np.corrcoef(np.concatenate([z, np.stack(normals(kw, jnp.arange(100_000), 1, 1))]))
    assert np.max(np.abs(c - np.eye(4))) < 0.015                   # draws and streams uncorrelated
    lag = np.corrcoef(z[0, :-1], z[0, 1:])[0, 1]
    assert abs(lag) < 0.015                                        # consecutive counters too
    assert np.all(np.isfinite(z)) and np.abs(z).max() < 7


def test_normals_depend_only_on_key_counter_stream():
    kw = key_words(jax.random.key(3))
    a = normals(kw, 17, 2, 5)
    b = jax.vmap(lambda c: jnp.stack(normals(kw, c, 2, 5)))(jnp.arange(10, 20))[7]
    np.testing.assert_array_equal(np.stack(a), np.asarray(b))
    other = normals(key_words(jax.random.key(4)), 17, 2, 5)
    assert not np.allclose(np.stack(a), np.stack(other))

