"""Counter-based Threefry noise: known-answer vectors, bit-exact against an independent
reference and against jax.random's Threefry (public API), and the normals' distribution (scipy
KS test) and independence."""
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


def _threefry2x32_reference(k0: int, k1: int, x0: int, x1: int) -> tuple[int, int]:
    """Threefry-2x32-20 in plain Python integers, written from the Random123 specification
    (Salmon et al. 2011): key schedule k0, k1, k0 ^ k1 ^ 0x1BD11BDA, a key injection every 4
    rounds, rotations (13, 15, 26, 6) and (17, 29, 16, 24) alternating."""
    m = 0xFFFFFFFF
    ks = (k0, k1, k0 ^ k1 ^ 0x1BD11BDA)
    rot = ((13, 15, 26, 6), (17, 29, 16, 24))
    x0, x1 = (x0 + ks[0]) & m, (x1 + ks[1]) & m
    for i in range(20):
        r = rot[(i // 4) % 2][i % 4]
        x0 = (x0 + x1) & m
        x1 = (((x1 << r) | (x1 >> (32 - r))) & m) ^ x0
        if i % 4 == 3:
            j = i // 4 + 1
            x0, x1 = (x0 + ks[j % 3]) & m, (x1 + ks[(j + 1) % 3] + j) & m
    return x0, x1


def test_reference_implementation_gives_the_known_answers():
    assert _threefry2x32_reference(0, 0, 0, 0) == (0x6b200159, 0x99ba4efe)
    assert _threefry2x32_reference(0x13198a2e, 0x03707344, 0x243f6a88, 0x85a308d3) == (0xc4923a9c, 0x483df7a0)


def test_threefry_matches_an_independent_reference():
    rng = np.random.default_rng(0)
    k0, k1, x0, x1 = rng.integers(0, 2 ** 32, size=(4, 200), dtype=np.uint64)
    a, b = threefry2x32(k0.astype(np.uint32), k1.astype(np.uint32), x0.astype(np.uint32), x1.astype(np.uint32))
    ref = np.array([_threefry2x32_reference(*map(int, v)) for v in zip(k0, k1, x0, x1)], np.uint64)
    np.testing.assert_array_equal(np.stack([np.asarray(a), np.asarray(b)], -1), ref)


@pytest.mark.parametrize("partitionable", [False, True])
def test_threefry_matches_jax_random_bits(partitionable):
    """Bit-exact against ``jax.random``'s own Threefry through its public API: 32-bit
    ``jax.random.bits`` of a threefry key are Threefry of the counters 0..n-1, split in two
    halves (x0, x1) classically, or (hi, lo) words of each counter, XOR-ed, when partitionable."""
    raw = jnp.array([0x9E3779B9, 0x7F4A7C15], jnp.uint32)
    key = jax.random.wrap_key_data(raw, impl="threefry2x32")
    n = 64
    with jax.threefry_partitionable(partitionable):
        ref = np.asarray(jax.random.bits(key, (n,), jnp.uint32))
    x = jnp.arange(n, dtype=jnp.uint32)
    if partitionable:
        a, b = threefry2x32(raw[0], raw[1], jnp.zeros(n, jnp.uint32), x)
        ours = np.asarray(a ^ b)
    else:
        a, b = threefry2x32(raw[0], raw[1], x[: n // 2], x[n // 2:])
        ours = np.concatenate([a, b])
    np.testing.assert_array_equal(ours, ref)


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

