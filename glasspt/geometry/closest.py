"""The closest of several candidate hits of one ray (shared by the sphere and quad loops)."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array


def closest_of(ts: Array, o: Array) -> tuple[Array, Array]:
    """``(t, index)`` of the smallest of the candidate distances ``ts`` (K,), K possibly 0.

    ``ts`` holds ``+inf`` for misses; the result is ``(+inf, -1)`` when every candidate misses
    or there are none. Ties go to the lowest index. ``o`` only fixes the float dtype of an
    empty result.
    """
    if ts.shape[0] == 0:
        return jnp.asarray(jnp.inf, dtype=jnp.result_type(o, float)), jnp.asarray(-1, jnp.int32)
    i = jnp.argmin(ts)
    t = ts[i]
    return t, jnp.where(jnp.isfinite(t), i.astype(jnp.int32), -1)
