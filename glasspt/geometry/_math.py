"""Small NaN-safe vector helpers shared by the intersection routines (private).

All helpers act on the last axis (length 3) and are safe to differentiate: where a value is
undefined (sqrt of 0, normalising a zero vector, dividing by 0) the forward value is a documented
fallback and the gradient is finite (the "double where" trick: the unsafe operation is never
evaluated on the bad input, so no ``0 * inf`` appears in the backward pass).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array


def dot(a: Array, b: Array) -> Array:
    """Dot product over the last axis: (..., 3), (..., 3) -> (...).

    Written as explicit component products on purpose: jaxlib 0.10.2's XLA:CPU miscompiles
    some fusions of ``jnp.sum(a * b, axis=-1)`` (YNNPACK reduce fusion; wrong values for large
    broadcast batches), while elementwise code is unaffected.
    """
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def max3(v: Array) -> Array:
    """Maximum over a last axis of length 3 (elementwise, no reduce op; see :func:`dot`)."""
    return jnp.maximum(jnp.maximum(v[..., 0], v[..., 1]), v[..., 2])


def min3(v: Array) -> Array:
    """Minimum over a last axis of length 3 (elementwise, no reduce op; see :func:`dot`)."""
    return jnp.minimum(jnp.minimum(v[..., 0], v[..., 1]), v[..., 2])


def cross(a: Array, b: Array) -> Array:
    """Cross product over the last axis: (..., 3), (..., 3) -> (..., 3)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def safe_sqrt(x: Array) -> Array:
    """sqrt(x) for x > 0, else 0; the gradient at x <= 0 is 0 (not inf/NaN)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def safe_div(num: Array, den: Array, fallback: float = 0.0) -> Array:
    """num / den where den != 0, else ``fallback``; finite gradients everywhere."""
    ok = den != 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), fallback)


def safe_normalize(v: Array) -> Array:
    """v / |v| over the last axis; a zero vector maps to zero (with zero gradient)."""
    n2 = dot(v, v)
    ok = n2 > 0
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)
    return v * inv[..., None]
