"""Counter-based random numbers: (seed, pixel, sample, dimension) fixes every value.

A 32-bit integer hash (Wellons' "lowbias32") is applied to a combination of the counters; no
state is carried between calls, so any path can be recomputed on its own, the same seed gives
the same image bit for bit, and changing the batch size changes nothing.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

_GOLDEN = 0x9E3779B9


def hash32(x: Array) -> Array:
    """lowbias32: a fast 32-bit avalanche hash of uint32 values."""
    x = x.astype(jnp.uint32)
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    x = x ^ (x >> 16)
    return x


def path_key(seed: Array, pixel: Array, sample: Array) -> Array:
    """A uint32 key naming one camera path."""
    k = hash32(jnp.asarray(seed, jnp.uint32) * jnp.uint32(_GOLDEN) + jnp.uint32(0x632BE5AB))
    k = hash32(k ^ jnp.asarray(pixel, jnp.uint32))
    return hash32(k ^ (jnp.asarray(sample, jnp.uint32) * jnp.uint32(0x85EBCA6B)))


def uniforms(key: Array, dim: Array | int, n: int) -> Array:
    """``n`` uniforms in [0, 1) for dimensions ``dim .. dim + n - 1`` of the path ``key``."""
    d = jnp.asarray(dim, jnp.uint32) + jnp.arange(n, dtype=jnp.uint32)
    bits = hash32(key ^ hash32(d * jnp.uint32(_GOLDEN) + jnp.uint32(1)))
    return (bits >> 8).astype(jnp.float32) * jnp.float32(1.0 / (1 << 24))
