"""Spherical area lights sampled by solid angle (uniform in the cone the sphere subtends).

Emitters are two-sided: a sphere light is seen with its emitted radiance from outside and from
inside (so a uniform emitting sphere around the scene is a white furnace). From a point outside
the sphere, directions are drawn uniformly in the cone of half-angle theta_max with
sin(theta_max) = r / |c - p|, pdf 1 / (2 pi (1 - cos theta_max)) per steradian; every direction
in the cone hits the sphere. From a point inside, directions are uniform on the whole sphere of
directions (pdf 1 / (4 pi)).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jax import Array

from ..mathutil import dot, normalize, safe_div, safe_sqrt, to_world


def _one_minus_cos_max(p: Array, center: Array, radius: Array) -> tuple[Array, Array, Array]:
    to_c = center - p
    dist2 = dot(to_c, to_c)
    inside = dist2 <= radius * radius
    sin2 = jnp.clip(safe_div(radius * radius, dist2), 0.0, 1.0)
    cos_max = safe_sqrt(1.0 - sin2)
    # 1 - cos computed as sin^2 / (1 + cos): no cancellation for small, distant lights.
    omc = sin2 / (1.0 + cos_max)
    return omc, inside, to_c


def cone_pdf(p: Array, center: Array, radius: Array) -> Array:
    """Solid-angle pdf of :func:`sample_cone` at any direction that hits the sphere."""
    omc, inside, _ = _one_minus_cos_max(p, center, radius)
    return jnp.where(inside, 1.0 / (4.0 * math.pi), safe_div(1.0, 2.0 * math.pi * omc))


def sample_cone(p: Array, center: Array, radius: Array, u: Array) -> tuple[Array, Array]:
    """Direction (3,) from ``p`` toward the sphere and its pdf; ``u`` (2,) uniforms."""
    omc, inside, to_c = _one_minus_cos_max(p, center, radius)
    one_minus_cos = jnp.where(inside, 2.0 * u[0], u[0] * omc)
    cos_t = 1.0 - one_minus_cos
    sin_t = safe_sqrt(one_minus_cos * (2.0 - one_minus_cos))
    phi = 2.0 * math.pi * u[1]
    axis = jnp.where(inside, jnp.array([0.0, 0.0, 1.0]), normalize(to_c))
    d = to_world(jnp.stack([sin_t * jnp.cos(phi), sin_t * jnp.sin(phi), cos_t]), axis)
    pdf = jnp.where(inside, 1.0 / (4.0 * math.pi), safe_div(1.0, 2.0 * math.pi * omc))
    return normalize(d), pdf
