"""Embree mesh backend: closest-hit queries on the host via ``embreex``, called from JAX.

``closest_prim`` is a ``jax.pure_callback`` with ``vmap_method="broadcast_all"``: under
``jax.vmap`` (also inside ``lax`` loops) the whole batch of rays reaches the host in one call,
traced by Embree (``tnear = 0``: origins are pre-offset by the caller), and only the primitive
ids come back (``-1`` where Embree reports no geometry). The caller recomputes the hit in JAX.

Inactive rays (zero direction) and non-finite ones must miss without costing a traversal
(Embree's traversal of a NaN ray takes about 100 us). JAX marks them itself, in the same
fused pass that produces the rays: such a ray reaches the host as a finite dummy with
``tfar = -1``, an empty interval that Embree rejects before its first box test, and every
other ray has ``tfar = 1e37``. The host call is then only Embree's loop over the rays; done in
numpy, this bookkeeping took as long as the traversal itself (3 ms and 1.4 ms against 4 ms for
32k bunny rays).

Thread safety: the Embree scene is committed once when the backend is built (embreex commits
lazily on the first ``run``, which would otherwise race between XLA's CPU threads), and each
host call holds a lock around ``EmbreeScene.run``; after commit, tracing is read-only.

Note: Embree's triangle test is watertight and differs from the Möller–Trumbore test of the
other backends; on shared edges/vertices the two may pick different (equally close) triangles,
and for a ray grazing an edge one may report a hit where the other misses.
"""

from __future__ import annotations

import threading

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int

__all__ = ["EmbreeBackend"]


class _EmbreeScene:
    """Host-side Embree scene (hashed by identity so it can be pytree aux data)."""

    def __init__(self, vertices: np.ndarray):
        from embreex import mesh_construction, rtcore_scene

        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        self.num_triangles = int(self.vertices.shape[0])
        self._lock = threading.Lock()
        self.scene = None
        self.mesh = None
        if self.num_triangles:
            self.scene = rtcore_scene.EmbreeScene()
            # Keep a reference to the mesh object: the scene does not own the Python wrapper.
            self.mesh = mesh_construction.TriangleMesh(self.scene, self.vertices)
            # Commit now (embreex commits lazily inside run()).
            z = np.zeros((1, 3), np.float32)
            self.scene.run(z, np.array([[0.0, 0.0, 1.0]], np.float32), query="INTERSECT", output=1)

    def trace(self, o: np.ndarray, d: np.ndarray, tfar: np.ndarray) -> np.ndarray:
        """o, d: (..., 3) finite float32 host arrays, tfar (...) float32 (negative: the ray is
        skipped) -> (...) int32 prim ids (-1 on a miss)."""
        if tfar.size == 0 or self.scene is None:
            return np.full(tfar.shape, -1, np.int32)
        return np.asarray(self._run(o, d, tfar, "INTERSECT"), np.int32).reshape(tfar.shape)

    def occluded(self, o: np.ndarray, d: np.ndarray, tfar: np.ndarray) -> np.ndarray:
        """As :meth:`trace`, but whether any triangle lies at ``0 <= t <= tfar``: (...) bool."""
        if tfar.size == 0 or self.scene is None:
            return np.zeros(tfar.shape, bool)
        res = np.asarray(self._run(o, d, tfar, "OCCLUDED")).reshape(tfar.shape)  # 0 occluded, -1 not
        # embreex reads occlusion off a negative tfar after the query, so a skipped ray's -1
        # would read as occluded.
        return (res != -1) & (np.asarray(tfar) > 0.0)

    def _run(self, o: np.ndarray, d: np.ndarray, tfar: np.ndarray, query: str) -> np.ndarray:
        """Embree's ``query`` on the flattened rays (embreex takes writable buffers only; JAX
        hands the callback read-only views)."""
        assert self.scene is not None
        n = tfar.size
        oo, dd, far = (np.require(np.reshape(x, shape), np.float32, ("C", "W"))
                       for x, shape in ((o, (n, 3)), (d, (n, 3)), (tfar, (n,))))
        with self._lock:
            return self.scene.run(oo, dd, dists=far, query=query)


_TFAR = 1e37
"""Far end of every active ray's interval (scene units)."""


def _prepared_rays(o, d, xp=jnp):
    """(o, d, tfar) for Embree: inactive (zero direction) and non-finite rays become the finite
    dummy ``o = 0, d = +z`` with ``tfar = -1``; the others keep their values with ``tfar =
    1e37``. ``o``, ``d``: (..., 3); ``xp`` is ``jax.numpy`` or ``numpy``."""
    finite = xp.all(xp.isfinite(o), axis=-1) & xp.all(xp.isfinite(d), axis=-1)
    active = finite & (xp.max(xp.abs(d), axis=-1) > 0.0)
    up = xp.asarray([0.0, 0.0, 1.0], xp.float32)
    o = xp.where(active[..., None], o, 0.0).astype(xp.float32)
    d = xp.where(active[..., None], d, up).astype(xp.float32)
    return o, d, xp.where(active, _TFAR, -1.0).astype(xp.float32)


@jax.tree_util.register_pytree_node_class
class EmbreeBackend:
    """:class:`~glasspt.geometry.backend.MeshBackend` backed by Embree (host CPU)."""

    name = "embree"

    def __init__(self, host: _EmbreeScene):
        self._host = host
        self.num_triangles = host.num_triangles

    @classmethod
    def from_vertices(cls, vertices: Float[np.ndarray, "T 3 3"]) -> EmbreeBackend:
        """Build the Embree scene from a (T, 3, 3) triangle soup (converted to float32)."""
        return cls(_EmbreeScene(vertices))

    def tree_flatten(self):
        return (), self._host

    @classmethod
    def tree_unflatten(cls, host, children):
        return cls(host)

    def trace_host(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Host (numpy) query: o, d (..., 3) -> (...) int32 prim ids, -1 on miss."""
        o, d = np.broadcast_arrays(np.asarray(o, np.float32), np.asarray(d, np.float32))
        return self._host.trace(*_prepared_rays(o, d, xp=np))

    def closest_prim(self, o: Float[Array, " 3"], d: Float[Array, " 3"]) -> Int[Array, ""]:
        """Index of the closest triangle hit (``t > 0``) or -1; per ray, vmappable, jittable."""
        o = lax.stop_gradient(jnp.asarray(o, jnp.float32))
        d = lax.stop_gradient(jnp.asarray(d, jnp.float32))
        if self.num_triangles == 0:
            return jnp.asarray(-1, jnp.int32)
        out = jax.ShapeDtypeStruct(o.shape[:-1], jnp.int32)
        return jax.pure_callback(self._host.trace, out, *_prepared_rays(o, d), vmap_method="broadcast_all")

    def occluded(self, o: Float[Array, " 3"], d: Float[Array, " 3"], tfar: Float[Array, ""]) -> Bool[Array, ""]:
        """Whether a triangle is hit at ``0 < t < tfar`` (False for ``tfar <= 0`` or ``d = 0``);
        per ray, vmappable, jittable. Embree's occlusion query: it stops at the first hit found."""
        o = lax.stop_gradient(jnp.asarray(o, jnp.float32))
        d = lax.stop_gradient(jnp.asarray(d, jnp.float32))
        tfar = lax.stop_gradient(jnp.asarray(tfar, jnp.float32))
        if self.num_triangles == 0:
            return jnp.asarray(False)
        o, d, far = _prepared_rays(o, d)
        far = jnp.where((far > 0.0) & (tfar > 0.0), jnp.minimum(tfar, _TFAR), -1.0)
        out = jax.ShapeDtypeStruct(o.shape[:-1], jnp.bool_)
        return jax.pure_callback(self._host.occluded, out, o, d, far, vmap_method="broadcast_all")
