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


def closest_candidate(t_of: Callable[[int | Array], Array], count: int, o: Array) -> tuple[Array, Array]:
    """``(t, index)`` of the nearest of candidates ``k = 0 .. count - 1`` (count possibly 0),
    whose distances ``t_of(k)`` are ``+inf`` for a miss: ``(+inf, -1)`` when every candidate
    misses or there are none; ties go to the lowest index. ``k`` is a Python int up to
    :data:`UNROLLED_MAX` candidates, a traced index above. ``o`` (the ray's origin) only fixes
    the float dtype of an empty result."""
    if count == 0:
        return jnp.asarray(jnp.inf, dtype=jnp.result_type(o, float)), jnp.asarray(-1, jnp.int32)
    ts = jax.vmap(t_of)(jnp.arange(count)) if count > UNROLLED_MAX else jnp.stack([t_of(k) for k in range(count)])
    i = jnp.argmin(ts)
    t = ts[i]
    return t, jnp.where(jnp.isfinite(t), i.astype(jnp.int32), -1)
