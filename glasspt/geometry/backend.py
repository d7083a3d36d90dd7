"""Mesh intersection backends behind one interface, and :func:`make_backend` to pick one.

A backend answers two questions per ray: *which* triangle is hit first (``t > 0``), and (for
shadow rays) is *any* triangle hit before a given distance? For the first it returns only the
primitive index; the caller recomputes the hit in JAX from that triangle's vertices
(:func:`glasspt.geometry.triangle.triangle_hit_details`) so that derivatives flow. Backend
inputs are therefore treated as non-differentiable (they are wrapped in ``lax.stop_gradient``).

Backends:

- ``"brute"`` (:mod:`.brute`): every ray against every triangle, argmin. Exact reference; only
  for small meshes.
- ``"embree"`` (:mod:`.embree`): Intel Embree on the host through ``embreex``, called from jitted
  code with ``jax.pure_callback`` (one host call per vmapped batch). CPU only in practice.
- ``"bvh"`` (:mod:`.bvh`): a binned-SAH BVH built in numpy and traversed in pure JAX
  (``lax.while_loop`` with a fixed stack); runs on any JAX device.

Every backend is a JAX pytree (arrays as leaves), so it can be closed over or passed as an
argument to ``jax.jit`` functions.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import jax
import numpy as np
from jaxtyping import Array, Bool, Float, Int

__all__ = ["BACKEND_KINDS", "AUTO_BRUTE_MAX_TRIANGLES", "MeshBackend", "make_backend", "embree_available"]

BACKEND_KINDS: tuple[str, ...] = ("auto", "brute", "embree", "bvh")
AUTO_BRUTE_MAX_TRIANGLES = 64
"""``kind="auto"`` uses brute force up to this many triangles."""


@runtime_checkable
class MeshBackend(Protocol):
    """Closest-hit and occlusion queries over one fixed triangle soup."""

    name: str
    num_triangles: int

    def closest_prim(self, o: Float[Array, " 3"], d: Float[Array, " 3"]) -> Int[Array, ""]:
        """Index of the closest triangle hit with ``t > 0`` by the ray ``o + t d``, or -1.

        Per ray: ``o``, ``d`` are (3,) float32 (``d`` need not be unit), the result is a ()
        int32 index into the ``vertices`` given to :func:`make_backend`. Works under ``jax.jit``
        and ``jax.vmap`` (and inside ``lax`` loops). Not differentiable (inputs are
        ``stop_gradient``-ed; the result is an integer).
        """
        ...

    def occluded(self, o: Float[Array, " 3"], d: Float[Array, " 3"], tfar: Float[Array, ""]) -> Bool[Array, ""]:
        """Whether any triangle is hit at ``0 < t < tfar`` by the ray ``o + t d`` (False where
        ``tfar <= 0``; ``tfar`` may be ``+inf``). Per ray, under the same rules as
        :meth:`closest_prim`; a backend may stop at the first hit it finds."""
        ...


def embree_available() -> bool:
    """True if ``embreex`` can be imported."""
    try:
        import embreex.mesh_construction
        import embreex.rtcore_scene  # noqa: F401
    except Exception:  # pragma: no cover - depends on the platform
        return False
    return True


def make_backend(
    kind: str,
    vertices: Float[np.ndarray, "T 3 3"],
    device: str | None = None,
) -> MeshBackend:
    """Build a mesh backend.

    Args:
      kind: one of ``"auto"``, ``"brute"``, ``"embree"``, ``"bvh"``. ``"auto"`` picks brute force
        if ``T <= 64``, else Embree if ``embreex`` imports and the platform is ``"cpu"``, else the
        JAX BVH.
      vertices: (T, 3, 3) triangle soup (triangle, corner, xyz) in scene units; converted to
        float32. ``T`` may be 0 (every query then returns -1).
      device: the JAX platform the backend will run on (``"cpu"``, ``"gpu"``, ...); ``None``
        means ``jax.default_backend()``. It steers ``"auto"`` and places the arrays of the
        brute/BVH backends on the first device of that platform.

    Raises:
      ValueError: unknown ``kind`` or badly shaped ``vertices``.
      ImportError: ``kind="embree"`` without ``embreex``.
    """
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float32))
    if v.ndim != 3 or v.shape[1:] != (3, 3):
        raise ValueError(f"vertices must have shape (T, 3, 3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices contain non-finite values")
    if kind not in BACKEND_KINDS:
        raise ValueError(f"unknown mesh backend {kind!r}; expected one of {BACKEND_KINDS}")
    platform = device if device is not None else jax.default_backend()
    if kind == "auto":
        if v.shape[0] <= AUTO_BRUTE_MAX_TRIANGLES:
            kind = "brute"
        elif platform == "cpu" and embree_available():
            kind = "embree"
        else:
            kind = "bvh"
    jax_device = jax.devices(platform)[0] if kind != "embree" else None
    if kind == "brute":
        from .brute import BruteBackend

        return BruteBackend.from_vertices(v, jax_device)
    if kind == "embree":
        from .embree import EmbreeBackend

        return EmbreeBackend.from_vertices(v)
    from .bvh import BVHBackend

    return BVHBackend.from_vertices(v, jax_device)
