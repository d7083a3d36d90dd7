"""Small vector helpers that stay NaN-free in values and in derivatives.

Every function works on the last axis and is safe to vmap. The "double where" pattern is used
wherever a square root, division or logarithm can meet zero: the unsafe branch is fed a harmless
value so that its (discarded) derivative is finite too.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

TINY = 1e-12


def dot(a: Array, b: Array) -> Array:
    """Dot product over the last axis."""
    return jnp.sum(a * b, axis=-1)


def safe_sqrt(x: Array) -> Array:
    """sqrt(max(x, 0)) with a finite derivative at and below zero (the derivative there is 0)."""
    ok = x > TINY
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def safe_norm(v: Array) -> Array:
    return safe_sqrt(dot(v, v))


def normalize(v: Array) -> Array:
    """v / |v|; a zero vector stays zero (and has zero derivative) instead of becoming NaN."""
    n2 = dot(v, v)
    ok = n2 > TINY * TINY
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)
    return v * inv[..., None]


def safe_div(a: Array, b: Array, eps: float = 1e-20) -> Array:
    """a / b where |b| > eps, else 0 (finite derivative everywhere)."""
    ok = jnp.abs(b) > eps
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


def safe_log(x: Array, floor: float = 1e-30) -> Array:
    """log(x) for x > floor, log(floor) below (so exp(t * safe_log(0)) underflows to 0, no NaN)."""
    ok = x > floor
    return jnp.where(ok, jnp.log(jnp.where(ok, x, 1.0)), jnp.log(floor))


def reflect(v: Array, n: Array) -> Array:
    """Mirror ``v`` about ``n``; both point away from the surface, so is the result."""
    return 2.0 * dot(v, n)[..., None] * n - v


def luminance(rgb: Array) -> Array:
    """Rec. 709 luminance of linear RGB."""
    return 0.2126 * rgb[..., 0] + 0.7152 * rgb[..., 1] + 0.0722 * rgb[..., 2]


def orthonormal_basis(n: Array) -> tuple[Array, Array]:
    """Two unit tangents t, b with (t, b, n) right-handed (Duff et al. 2017, branch-free)."""
    sign = jnp.where(n[..., 2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + n[..., 2])
    b = n[..., 0] * n[..., 1] * a
    t = jnp.stack([1.0 + sign * n[..., 0] ** 2 * a, sign * b, -sign * n[..., 0]], axis=-1)
    bt = jnp.stack([b, sign + n[..., 1] ** 2 * a, -n[..., 1]], axis=-1)
    return t, bt


def to_world(local: Array, n: Array) -> Array:
    """Map a direction from the frame whose +z is ``n`` to world space."""
    t, b = orthonormal_basis(n)
    return local[..., 0:1] * t + local[..., 1:2] * b + local[..., 2:3] * n


def cross(a: Array, b: Array) -> Array:
    """Cross product over the last axis."""
    return jnp.cross(a, b)
