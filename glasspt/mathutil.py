"""Small vector helpers shared by every module, NaN-free in values and in derivatives.

All act on the last axis (length 3) and are safe to vmap. Where a value is undefined (sqrt of a
negative, normalising a zero vector, dividing by zero) the forward value is a documented fallback
and the derivative is finite: the "double where" trick feeds the unsafe operation a harmless
input, so no ``0 * inf`` appears in the backward pass.

Two dot products, chosen by measurement on XLA:CPU (with the YNN fusions off, see
:mod:`glasspt._xla`): :func:`dot` (``sum(a * b, -1)``) for per-path vectors, and
:func:`dot_components` (written out) for the intersection routines, whose batches over rays x
primitives ran about twice as fast with it; the other way round halves the renderer's speed.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array


def dot(a: Array, b: Array) -> Array:
    """Dot product over the last axis: (..., 3), (..., 3) -> (...)."""
    return jnp.sum(a * b, axis=-1)


def dot_components(a: Array, b: Array) -> Array:
    """Dot product over the last axis, written out component by component (see the module doc)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def cross(a: Array, b: Array) -> Array:
    """Cross product over the last axis: (..., 3), (..., 3) -> (..., 3)."""
    return jnp.cross(a, b)


def max3(v: Array) -> Array:
    """Largest of the three components: (..., 3) -> (...)."""
    return jnp.max(v, axis=-1)


def min3(v: Array) -> Array:
    """Smallest of the three components: (..., 3) -> (...)."""
    return jnp.min(v, axis=-1)


def mean3(v: Array) -> Array:
    """Mean of the three components: (..., 3) -> (...)."""
    return jnp.mean(v, axis=-1)


def safe_sqrt(x: Array) -> Array:
    """sqrt(x) for x > 0, else 0; the derivative at x <= 0 is 0 (not inf or NaN)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def safe_div(num: Array | float, den: Array, fallback: float = 0.0, eps: float = 0.0) -> Array:
    """num / den where |den| > eps, else ``fallback``; finite derivatives everywhere."""
    ok = jnp.abs(den) > eps
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), fallback)


def normalize(v: Array) -> Array:
    """v / |v| over the last axis; a zero vector stays zero (with zero derivative)."""
    n2 = dot(v, v)
    ok = n2 > 0
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)
    return v * inv[..., None]


normalize = normalize


def safe_log(x: Array, floor: float = 1e-30) -> Array:
    """log(x) for x > floor, log(floor) below: finite, with a finite derivative (no NaN)."""
    ok = x > floor
    return jnp.where(ok, jnp.log(jnp.where(ok, x, 1.0)), jnp.log(floor))


def reflect(v: Array, n: Array) -> Array:
    """Mirror ``v`` about ``n``; both point away from the surface, and so does the result."""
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
