"""Ray-sphere intersection (JAX, per ray; vmap for batches).

Conventions
-----------
- A ray is ``o + t*d`` with origin ``o`` (3,) and direction ``d`` (3,) in scene units. ``d`` need
  not be unit length; ``t`` is then in units of ``|d|`` (for unit ``d`` it is a distance).
- ``t_min = 0``: only hits with ``t > 0`` count. Callers offset secondary-ray origins themselves
  (e.g. along the normal), these routines add no epsilon.
- A miss is ``t = +inf`` (never NaN). Rays starting inside a sphere hit the far root.
- All routines are differentiable with finite (NaN-free) gradients with respect to the ray, the
  centre and the radius, including tangent (grazing) rays and misses (gradient 0 on a miss).

Numerics: with ``b' = d.(o - c)`` and ``f = (o - c) - (b'/|d|^2) d`` (the vector from the centre
to the ray's closest point), the discriminant is evaluated as ``|d|^2 (r^2 - |f|^2)`` (pbrt-v4),
which avoids the cancellation of ``b'^2 - |d|^2 c`` for small/distant spheres, and the roots use
the stable quadratic ``q = -(b' + sign(b') sqrt(disc))``, ``t0 = q/|d|^2``, ``t1 = c/q``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array
from jaxtyping import ArrayLike, Float, Int

from ..mathutil import dot_components as dot
from ..mathutil import normalize, safe_div, safe_sqrt
from .closest import closest_candidate

__all__ = ["intersect_sphere", "intersect_spheres", "sphere_normal"]


def intersect_sphere(
    o: Float[ArrayLike, " 3"],
    d: Float[ArrayLike, " 3"],
    center: Float[ArrayLike, " 3"],
    radius: Float[ArrayLike, ""],
) -> Float[Array, ""]:
    """Smallest ``t > 0`` with ``|o + t d - center| = radius``, or ``+inf`` on a miss.

    Args:
      o: (3,) ray origin.
      d: (3,) ray direction (any non-zero length; ``t`` is measured in units of ``|d|``).
      center: (3,) sphere centre.
      radius: () sphere radius (> 0; the sign is ignored, ``r^2`` is used).

    Returns:
      () float ``t``: the near root if it is > 0, else the far root if > 0 (ray starts inside),
      else ``+inf``. A tangent ray (discriminant exactly 0) counts as a hit at its touching point.
      A zero direction is a miss.
    """
    o = jnp.asarray(o)
    d = jnp.asarray(d)
    center = jnp.asarray(center)
    radius = jnp.asarray(radius)
    oc = o - center
    a = dot(d, d)
    bp = dot(d, oc)  # b' = b / 2
    f = oc - safe_div(bp, a)[..., None] * d
    disc = a * (radius * radius - dot(f, f))
    c = dot(oc, oc) - radius * radius
    s = safe_sqrt(disc)  # 0 (with 0 gradient) when disc <= 0
    q = -(bp + jnp.where(bp >= 0, s, -s))
    # q == 0 only if b' == 0 and disc == 0: a ray tangent at its own origin, both roots are 0.
    t0 = safe_div(q, a, fallback=0.0)
    t1 = safe_div(c, q, fallback=0.0)
    t_near = jnp.minimum(t0, t1)
    t_far = jnp.maximum(t0, t1)
    hit_geom = (disc >= 0) & (a > 0)
    t = jnp.where(t_near > 0, t_near, jnp.where(t_far > 0, t_far, jnp.inf))
    return jnp.where(hit_geom, t, jnp.inf)


def sphere_normal(
    p: Float[ArrayLike, " 3"],
    center: Float[ArrayLike, " 3"],
    radius: Float[ArrayLike, ""],
) -> Float[Array, " 3"]:
    """Outward unit normal ``(p - center)/|p - center|`` at a point ``p`` (3,) on the sphere.

    ``radius`` is accepted for symmetry with :func:`intersect_sphere`; the normal is renormalised
    from ``p - center`` so that a hit point that is off the surface by rounding still gives a unit
    vector. Returns (3,); ``p == center`` gives the zero vector (finite gradient).
    """
    del radius
    return normalize(jnp.asarray(p) - jnp.asarray(center))


def intersect_spheres(
    o: Float[ArrayLike, " 3"],
    d: Float[ArrayLike, " 3"],
    centers: Float[ArrayLike, "S 3"],
    radii: Float[ArrayLike, " S"],
) -> tuple[Float[Array, ""], Int[Array, ""]]:
    """Closest hit of one ray against ``S`` spheres.

    Args:
      o, d: (3,) ray origin and direction.
      centers: (S, 3); radii: (S,). ``S`` may be 0.

    Returns:
      ``(t, index)``: () float closest ``t > 0`` (``+inf`` on a miss) and () int32 index of the
      sphere hit (``-1`` on a miss). Ties go to the lowest index.
    """
    centers = jnp.asarray(centers)
    radii = jnp.asarray(radii)
    o = jnp.asarray(o)
    d = jnp.asarray(d)
    return closest_candidate(lambda k: intersect_sphere(o, d, centers[k], radii[k]), centers.shape[0], o)
