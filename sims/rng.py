"""Counter-based Gaussian noise for the batched simulator: Threefry-2x32 used as a hash.

``jax.random.normal(jax.random.fold_in(key, tick), ...)`` inside a 400 Hz ``lax.scan`` costs one
key derivation per tick and, on CPU, JAX lowers Threefry to a rolled 5-step loop whose loop-carry
copies dominate (measured ~250 ns of a ~1 us simulated tick). Threefry is a counter-based
generator, so it can be called directly on (sample key, tick, draw index) with no key splitting:
:func:`threefry2x32` is the same 20-round Threefry-2x32 as ``jax.random`` (tested bit-exact against
``jax.random``'s own implementation), unrolled, and :func:`normals` maps its words to standard
normals the way ``jax.random.normal`` does (uniform on (-1, 1), then sqrt(2) erf^-1).

Each simulated sample gets its key words from ``jax.random.fold_in(key, sample_id)`` once; a draw is
then identified by (tick, stream, index), so results do not depend on chunking or batch size.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_ROT = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def _rotl(v, d: int):
    return (v << np.uint32(d)) | (v >> np.uint32(32 - d))


def threefry2x32(k0, k1, x0, x1):
    """Threefry-2x32 (20 rounds) of the counter words (x0, x1) under key (k0, k1); uint32 arrays
    (broadcast together). Returns two uint32 arrays."""
    k0, k1, x0, x1 = (jnp.asarray(a, jnp.uint32) for a in (k0, k1, x0, x1))
    ks = (k0, k1, k0 ^ k1 ^ _PARITY)
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for block in range(5):
        for r in _ROT[block % 2]:
            x0 = x0 + x1
            x1 = _rotl(x1, r) ^ x0
        x0 = x0 + ks[(block + 1) % 3]
        x1 = x1 + ks[(block + 2) % 3] + np.uint32(block + 1)
    return x0, x1


def key_words(key):
    """The two uint32 words of a PRNG key (typed ``jax.random.key`` or raw uint32[2])."""
    raw = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return raw[..., 0], raw[..., 1]


def _unit_open(bits, dtype):
    """uint32 -> floats uniform on the open interval (-1, 1) (23 random mantissa bits)."""
    one = jax.lax.bitcast_convert_type((bits >> np.uint32(9)) | np.uint32(0x3F800000), jnp.float32)
    u = (one - 1.0) * 2.0 - 1.0                       # [-1, 1 - 2^-22]
    return (u + np.float32(2.0 ** -23)).astype(dtype)  # (-1, 1), symmetric


def normals(kw, counter, stream: int, n: int, dtype=jnp.float32, start: int = 0):
    """``n`` standard normals (tuple of arrays) for key words ``kw`` at integer ``counter`` (e.g. the
    tick index) in draw ``stream`` (a small static int separating sensor and turbulence draws).
    ``start`` (even, static): the index of the first draw in the stream, so a caller can draw a
    part of a stream's numbers (the same numbers as the matching slice of a draw from 0)."""
    if start % 2:
        raise ValueError(f"normals: start = {start} must be even (draws come in pairs)")
    k0, k1 = kw
    c = jnp.asarray(counter).astype(jnp.uint32)
    out = []
    for j in range(start // 2, start // 2 + (n + 1) // 2):
        a, b = threefry2x32(k0, k1, c, np.uint32(stream * 65536 + j))
        out += [a, b]
    return tuple(np.sqrt(2.0).astype(dtype) * jax.lax.erf_inv(_unit_open(w, dtype)) for w in out[:n])
