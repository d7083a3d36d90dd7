"""The closest of several candidate hits of one ray (shared by the sphere and quad loops)."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import Array

UNROLLED_MAX = 32
"""Up to this many candidates, each one's distance is its own expression (a Python loop), stacked;
more are tested by one vmapped expression. Vmapped inside the vmap over rays, the test is one
(rays, candidates) loop of XLA:CPU, vectorised along the short candidate axis; written out, each
candidate's test is a loop along the rays (on scene1, 11 quads and 3 spheres, the shadow rays'
share of the render's op time fell from 12% to 5%; docs/results.md). Above the bound the
written-out tests would lengthen the compile."""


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


def candidate_distances(t_of: Callable[[int | Array], Array], count: int, o: Array) -> Array:
    """(count,) distances ``t_of(k)`` of candidates ``k = 0 .. count - 1`` (for :func:`closest_of`):
    ``k`` a Python int up to :data:`UNROLLED_MAX` candidates, a traced index above."""
    if count == 0:
        return jnp.zeros((0,), jnp.result_type(o, float))
    if count > UNROLLED_MAX:
        return jax.vmap(t_of)(jnp.arange(count))
    return jnp.stack([t_of(k) for k in range(count)])
