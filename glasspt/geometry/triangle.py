"""Ray-triangle intersection (Möller–Trumbore) and differentiable hit details (JAX, per ray).

Conventions
-----------
- Ray ``o + t*d`` (scene units; ``t`` in units of ``|d|``), hits need ``t > 0`` (``t_min = 0``;
  callers pre-offset secondary-ray origins). A miss is ``t = +inf``, never NaN.
- Triangle ``(v0, v1, v2)``; a hit point is ``(1 - b1 - b2) v0 + b1 v1 + b2 v2`` with barycentrics
  ``b1, b2 >= 0``, ``b1 + b2 <= 1``. Two-sided: hits count from either side.
- Geometric normal ``normalize((v1 - v0) x (v2 - v0))`` follows the winding and is NOT flipped
  toward the ray (the caller flips it).
- Rays (numerically) parallel to the triangle's plane miss: ``det^2 <= PARALLEL_EPS^2 |d|^2
  |e1|^2 |e2|^2`` with ``det = e1 . (d x e2)``, i.e. the ray is within ~1e-7 rad of the plane.
- Gradients with respect to the ray and the vertices are finite everywhere (divisions are guarded
  with the double-``where`` trick); on a miss they are 0.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array
from jaxtyping import ArrayLike, Bool, Float

from ..mathutil import cross, normalize, safe_div
from ..mathutil import dot_components as dot

__all__ = ["PARALLEL_EPS", "intersect_triangle", "triangle_hit_details"]

PARALLEL_EPS = 1e-7
"""Relative threshold on |det| below which a ray counts as parallel to a triangle/quad plane."""


def _mt(o: Array, d: Array, v0: Array, e1: Array, e2: Array) -> tuple[Array, Array, Array, Array]:
    """Möller–Trumbore core, broadcasting over leading axes.

    Returns ``(t, b1, b2, ok)`` where ``ok`` says the ray is not parallel to the plane; ``t, b1,
    b2`` are finite (0 where not ``ok``) and their gradients too. No range checks here.
    """
    pvec = cross(d, e2)
    det = dot(e1, pvec)
    scale = dot(d, d) * dot(e1, e1) * dot(e2, e2)
    ok = det * det > (PARALLEL_EPS * PARALLEL_EPS) * scale
    inv_det = safe_div(1.0, jnp.where(ok, det, 0.0))
    tvec = o - v0
    b1 = dot(tvec, pvec) * inv_det
    qvec = cross(tvec, e1)
    b2 = dot(d, qvec) * inv_det
    t = dot(e2, qvec) * inv_det
    return t, b1, b2, ok


def _triangle_t(o: Array, d: Array, v0: Array, e1: Array, e2: Array) -> Array:
    """``t`` of the Möller–Trumbore hit (``+inf`` on a miss), broadcasting over leading axes.

    This is the test used by the brute-force and BVH mesh backends (and by
    :func:`intersect_triangle`), so that they agree up to XLA's float rounding choices.
    """
    t, b1, b2, ok = _mt(o, d, v0, e1, e2)
    hit = ok & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > 0)
    return jnp.where(hit, t, jnp.inf)


def intersect_triangle(
    o: Float[ArrayLike, " 3"],
    d: Float[ArrayLike, " 3"],
    v0: Float[ArrayLike, " 3"],
    v1: Float[ArrayLike, " 3"],
    v2: Float[ArrayLike, " 3"],
) -> tuple[Float[Array, ""], Float[Array, ""], Float[Array, ""]]:
    """Two-sided Möller–Trumbore ray-triangle test.

    Args:
      o, d: (3,) ray origin and direction.
      v0, v1, v2: (3,) triangle vertices.

    Returns:
      ``(t, b1, b2)``, each (): ``t > 0`` of the hit or ``+inf`` on a miss, and the barycentrics of
      ``v1`` and ``v2`` at the hit (0 on a miss).
    """
    o, d, v0, v1, v2 = (jnp.asarray(x) for x in (o, d, v0, v1, v2))
    e1 = v1 - v0
    e2 = v2 - v0
    t, b1, b2, ok = _mt(o, d, v0, e1, e2)
    hit = ok & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > 0)
    return jnp.where(hit, t, jnp.inf), jnp.where(hit, b1, 0.0), jnp.where(hit, b2, 0.0)


def triangle_hit_details(
    o: Float[ArrayLike, " 3"],
    d: Float[ArrayLike, " 3"],
    tri_vertices: Float[ArrayLike, "3 3"],
    tri_normals: Float[ArrayLike, "3 3"],
    smooth: bool | Bool[ArrayLike, ""],
) -> tuple[Float[Array, ""], Float[Array, " 3"], Float[Array, " 3"], Float[Array, " 3"]]:
    """Differentiable hit of a ray with a triangle already chosen by a mesh backend.

    The backend (Embree/BVH/brute force) only says *which* triangle is hit; this recomputes the hit
    in JAX so that derivatives flow to the ray and the vertices. Because the backend has already
    decided that the triangle is hit, the barycentric range is NOT re-checked here (a hit on a
    shared edge found by Embree may be a hair outside [0, 1] in Möller–Trumbore); only a ray
    parallel to the plane gives ``t = +inf``.

    Args:
      o, d: (3,) ray origin and direction.
      tri_vertices: (3, 3) vertices ``v0, v1, v2`` (rows).
      tri_normals: (3, 3) per-vertex shading normals (rows); ignored (may be zeros) if not smooth.
      smooth: Python bool or traced () bool: interpolate ``tri_normals`` or use the face normal.

    Returns:
      ``(t, p, geometric_normal, shading_normal)``: () ray parameter of the plane hit, (3,) hit
      point ``o + t d``, (3,) unit ``normalize((v1 - v0) x (v2 - v0))`` (not flipped toward the
      ray), (3,) unit shading normal ``normalize((1-b1-b2) n0 + b1 n1 + b2 n2)`` if smooth else
      the geometric normal. If ``t`` is ``+inf`` (parallel ray) ``p`` is not meaningful (it is
      ``o``), the normals still are.
    """
    o = jnp.asarray(o)
    d = jnp.asarray(d)
    verts = jnp.asarray(tri_vertices)
    v0, v1, v2 = verts[0], verts[1], verts[2]
    e1 = v1 - v0
    e2 = v2 - v0
    t, b1, b2, ok = _mt(o, d, v0, e1, e2)
    p = o + jnp.where(ok, t, 0.0) * d
    t = jnp.where(ok, t, jnp.inf)
    ng = normalize(cross(e1, e2))

    def interp() -> Array:
        n = jnp.asarray(tri_normals)
        ns = (1.0 - b1 - b2) * n[0] + b1 * n[1] + b2 * n[2]
        ns = normalize(ns)
        # A degenerate interpolated normal (e.g. zeros passed) falls back to the face normal.
        return jnp.where(dot(ns, ns) > 0, ns, ng)

    if isinstance(smooth, bool):
        ns = interp() if smooth else ng
    else:
        ns = jnp.where(jnp.asarray(smooth), interp(), ng)
    return t, p, ng, ns
