"""Ray-primitive intersection for glasspt: spheres, quads, triangles and mesh backends.

Conventions shared by every routine here: rays are ``o + t*d`` in scene units, hits need
``t > 0`` (``t_min = 0``, the caller offsets secondary-ray origins), a miss is ``t = +inf``
(never NaN) and an index of -1, normals are not flipped toward the ray. The analytic routines
are per ray (use ``jax.vmap``) and have finite gradients everywhere; the mesh backends only
return which triangle is hit (see :mod:`glasspt.geometry.backend`).
"""

from .backend import BACKEND_KINDS, MeshBackend, embree_available, make_backend
from .quad import intersect_quad, intersect_quads, quad_normal
from .sphere import intersect_sphere, intersect_spheres, sphere_normal
from .triangle import intersect_triangle, triangle_hit_details

__all__ = [
    "BACKEND_KINDS",
    "MeshBackend",
    "embree_available",
    "intersect_quad",
    "intersect_quads",
    "intersect_sphere",
    "intersect_spheres",
    "intersect_triangle",
    "make_backend",
    "quad_normal",
    "sphere_normal",
    "triangle_hit_details",
]
