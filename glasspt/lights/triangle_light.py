"""Emissive triangles as area lights: a point drawn uniformly on the triangle, pdf per steradian.

A point ``y`` uniform on the triangle has area density ``1 / A``; seen from ``p`` it is the
direction ``w = (y - p) / |y - p|`` with solid-angle density ``|y - p|^2 / (A |cos theta_y|)``,
theta_y the angle between ``w`` and the triangle's normal. Emitters are two-sided, as spheres
are, hence ``|cos|``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array
from jaxtyping import Float

from ..mathutil import cross, dot, normalize, safe_div, safe_sqrt

__all__ = ["sample_triangle_point", "triangle_area", "triangle_solid_angle_pdf"]


def triangle_area(vertices: Float[Array, "... 3 3"]) -> Float[Array, " ..."]:
    """Area of triangles ``(v0, v1, v2)`` (rows), in scene units squared."""
    n = cross(vertices[..., 1, :] - vertices[..., 0, :], vertices[..., 2, :] - vertices[..., 0, :])
    return 0.5 * safe_sqrt(dot(n, n))


def sample_triangle_point(vertices: Float[Array, "3 3"], u: Float[Array, " 2"]) -> Array:
    """A point uniform on the triangle (the square-root map of two uniforms to barycentrics)."""
    s = safe_sqrt(u[0])  # u = 0 can be drawn: no sqrt(0) in forward mode
    b0, b1 = 1.0 - s, u[1] * s
    return b0 * vertices[0] + b1 * vertices[1] + (1.0 - b0 - b1) * vertices[2]


def triangle_solid_angle_pdf(p: Float[Array, " 3"], y: Float[Array, " 3"],
                             vertices: Float[Array, "3 3"]) -> Array:
    """Solid-angle pdf at ``p`` of the direction toward ``y`` on the triangle, for a point drawn
    uniformly on it (0 where the direction grazes the plane)."""
    to_y = y - p
    dist2 = dot(to_y, to_y)
    n = normalize(cross(vertices[1] - vertices[0], vertices[2] - vertices[0]))
    cos_y = jnp.abs(dot(normalize(to_y), n))
    return safe_div(dist2, triangle_area(vertices) * cos_y, eps=1e-30)
