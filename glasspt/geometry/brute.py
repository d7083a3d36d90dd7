"""Brute-force mesh backend: each ray against every triangle (Möller–Trumbore), argmin over t.

Cost is O(T) per ray; meant for small meshes and as the ground truth in tests. Ties in ``t`` go
to the lowest triangle index.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from .triangle import _triangle_t

__all__ = ["BruteBackend"]


@jax.tree_util.register_pytree_node_class
class BruteBackend:
    """:class:`~glasspt.geometry.backend.MeshBackend` testing all ``T`` triangles per ray."""

    name = "brute"

    def __init__(self, v0: Array, e1: Array, e2: Array):
        self.v0 = v0  # (T, 3) float32
        self.e1 = e1  # (T, 3) v1 - v0
        self.e2 = e2  # (T, 3) v2 - v0
        self.num_triangles = int(v0.shape[0])

    @classmethod
    def from_vertices(cls, vertices: Float[np.ndarray, "T 3 3"], device: Any = None) -> BruteBackend:
        """From a (T, 3, 3) float32 triangle soup; arrays are put on ``device`` (a jax.Device)."""
        v = np.asarray(vertices, dtype=np.float32)
        arrs = (v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return cls(*(jax.device_put(np.ascontiguousarray(a), device) for a in arrs))

    def tree_flatten(self):
        return (self.v0, self.e1, self.e2), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children)

    def closest_t(self, o: Float[Array, " 3"], d: Float[Array, " 3"]) -> tuple[Float[Array, ""], Int[Array, ""]]:
        """``(t, index)`` of the closest hit (``+inf, -1`` on a miss); per ray, vmappable."""
        o = lax.stop_gradient(jnp.asarray(o, jnp.float32))
        d = lax.stop_gradient(jnp.asarray(d, jnp.float32))
        if self.num_triangles == 0:
            return jnp.asarray(jnp.inf, jnp.float32), jnp.asarray(-1, jnp.int32)
        ts = _triangle_t(o, d, self.v0, self.e1, self.e2)  # (T,)
        i = jnp.argmin(ts)
        t = ts[i]
        return t, jnp.where(jnp.isfinite(t), i.astype(jnp.int32), -1)

    def closest_prim(self, o: Float[Array, " 3"], d: Float[Array, " 3"]) -> Int[Array, ""]:
        """Index of the closest triangle hit (``t > 0``) or -1; per ray, vmappable."""
        return self.closest_t(o, d)[1]

    def occluded(self, o: Float[Array, " 3"], d: Float[Array, " 3"], tfar: Float[Array, ""]) -> Bool[Array, ""]:
        """Whether a triangle is hit at ``0 < t < tfar`` (False for ``tfar <= 0``); per ray."""
        return self.closest_t(o, d)[0] < lax.stop_gradient(tfar)
