"""Closest hit of one ray against every primitive of the scene, and the shadow ray's question.

Spheres and quads are few and tested exhaustively in JAX. Mesh triangles go through a
:class:`glasspt.geometry.backend.MeshBackend`, which only returns the id of the closest triangle
(computed on stop-gradient rays); the hit itself is then recomputed in JAX from that triangle so
that derivatives flow through the hit point, distance and normals. A shadow ray needs no hit:
:func:`reaches_first` asks the backend only whether a triangle lies before the target.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from ..core.arrays import DeviceGeometry
from ..core.hit import NONE, QUAD, SPHERE, TRIANGLE, Hit
from ..geometry.quad import intersect_quads, quad_normal
from ..geometry.sphere import intersect_spheres, sphere_normal
from ..geometry.triangle import triangle_hit_details

__all__ = ["SHADOW_EPS", "closest_hit", "reaches_first"]


def _finite(t: Array) -> Array:
    """t where finite, else 0: a miss's t = inf must not reach a point (its derivative would be
    0 * inf = NaN even where a later ``where`` discards the point)."""
    return jnp.where(jnp.isfinite(t), t, 0.0)


def closest_hit(geo: DeviceGeometry, backend, o: Array, d: Array) -> Hit:
    """Closest hit with t > 0 of the ray o + t d (d unit). ``backend`` may be None if no triangles."""
    t_s, i_s = intersect_spheres(o, d, geo.sphere_center, geo.sphere_radius)
    t_q, i_q = intersect_quads(o, d, geo.quad_corner, geo.quad_edge1, geo.quad_edge2)
    inf = jnp.asarray(jnp.inf, jnp.float32)
    zero3 = jnp.zeros(3, jnp.float32)

    best_t, kind, index = t_s, jnp.where(i_s >= 0, SPHERE, NONE), i_s
    take_q = t_q < best_t
    best_t = jnp.where(take_q, t_q, best_t)
    kind = jnp.where(take_q, QUAD, kind)
    index = jnp.where(take_q, i_q, index)

    if geo.sphere_center.shape[0] > 0:
        js = jnp.maximum(i_s, 0)
        c = geo.sphere_center[js]
        p_s = o + _finite(t_s) * d
        n_s = sphere_normal(p_s, c, geo.sphere_radius[js])
        m_s = geo.sphere_material[js]
    else:
        p_s, n_s, m_s = zero3, zero3, jnp.int32(0)

    if geo.quad_corner.shape[0] > 0:
        jq = jnp.maximum(i_q, 0)
        n_q = quad_normal(geo.quad_edge1[jq], geo.quad_edge2[jq])
        m_q = geo.quad_material[jq]
    else:
        n_q, m_q = zero3, jnp.int32(0)

    p = jnp.where(take_q, o + _finite(t_q) * d, p_s)
    ng = jnp.where(take_q, n_q, n_s)
    ns = ng
    material = jnp.where(take_q, m_q, m_s)

    if geo.tri_vertices.shape[0] > 0:
        prim = backend.closest_prim(jax.lax.stop_gradient(o), jax.lax.stop_gradient(d))
        jt = jnp.maximum(prim, 0)
        t_t, p_t, ng_t, ns_t = triangle_hit_details(
            o, d, geo.tri_vertices[jt], geo.tri_normals[jt], geo.tri_smooth[jt]
        )
        t_t = jnp.where(prim >= 0, t_t, inf)
        take_t = t_t < best_t
        best_t = jnp.where(take_t, t_t, best_t)
        kind = jnp.where(take_t, TRIANGLE, kind)
        index = jnp.where(take_t, prim, index)
        p = jnp.where(take_t, p_t, p)
        ng = jnp.where(take_t, ng_t, ng)
        ns = jnp.where(take_t, ns_t, ns)
        material = jnp.where(take_t, geo.tri_material[jt], material)

    found = kind != NONE
    return Hit(
        jnp.where(found, best_t, inf), jnp.where(found, p, o), ng, ns, jnp.where(found, material, 0).astype(jnp.int32),
        kind.astype(jnp.int32), jnp.where(found, index, -1).astype(jnp.int32),
    )


SHADOW_EPS = 1e-4
"""A triangle target counts as reached when no other triangle lies before ``(1 - SHADOW_EPS)``
of its distance, so that the target (and an emitter's own coplanar neighbours) never shadow it."""


def reaches_first(geo: DeviceGeometry, backend, o: Array, d: Array, kind: Array, index: Array) -> Array:
    """() bool: whether the first primitive hit (t > 0) by the ray ``o + t d`` is ``index`` of
    ``kind`` (``SPHERE`` or ``TRIANGLE``), or for ``kind == NONE`` whether the ray hits nothing.

    The answer of :func:`closest_hit`'s ``(kind, prim)``, without its hit point: spheres and
    quads are tested in JAX, the mesh by the backend's occlusion query up to the target's
    distance (for a triangle, the distance to its plane, as the ray was aimed at a point on it;
    shortened by :data:`SHADOW_EPS`). A ray that cannot reach its target (or is inactive, d = 0)
    does not ask the backend. Not differentiable (a visibility is discrete).
    """
    o, d = jax.lax.stop_gradient(o), jax.lax.stop_gradient(d)
    t_s, i_s = intersect_spheres(o, d, geo.sphere_center, geo.sphere_radius)
    t_q, _ = intersect_quads(o, d, geo.quad_corner, geo.quad_edge1, geo.quad_edge2)
    inf = jnp.asarray(jnp.inf, jnp.float32)
    # The target's distance where spheres and quads do not hide it (inf: it is hidden or missed).
    sphere_first = (kind == SPHERE) & (i_s == index) & (t_s <= t_q)
    t_target = jnp.where(sphere_first, t_s, inf)
    tfar = t_target
    if geo.tri_vertices.shape[0] > 0:
        verts = geo.tri_vertices[jnp.maximum(index, 0)]
        t_plane = triangle_hit_details(o, d, verts, jnp.zeros((3, 3), jnp.float32), False)[0]
        tri_first = (kind == TRIANGLE) & (t_plane > 0.0) & jnp.isfinite(t_plane) & (jnp.minimum(t_s, t_q) > t_plane)
        t_target = jnp.where(tri_first, t_plane, t_target)
        tfar = jnp.where(tri_first, t_plane * (1.0 - SHADOW_EPS), tfar)
    free = (kind == NONE) & ~jnp.isfinite(jnp.minimum(t_s, t_q))
    reachable = jnp.isfinite(t_target) | free
    if geo.tri_vertices.shape[0] == 0:
        return reachable
    # an unreachable target skips the query (tfar -1); every backend skips an inactive ray itself
    blocked = backend.occluded(o, d, jnp.where(free, inf, jnp.where(reachable, tfar, -1.0)))
    return reachable & ~blocked
