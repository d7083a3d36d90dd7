"""Ray-parallelogram ("quad") intersection (JAX, per ray).

A quad is ``corner + a*edge1 + b*edge2`` for ``a, b`` in [0, 1]; its normal is
``normalize(edge1 x edge2)`` (the caller flips it toward the ray). Quads are two-sided. Rays are
``o + t*d`` with hits at ``t > 0`` (``t_min = 0``, origins pre-offset by the caller); a miss is
``t = +inf``. Rays parallel to the plane (within ~1e-7 rad, see
:data:`glasspt.geometry.triangle.PARALLEL_EPS`) miss. The test is Möller–Trumbore with the
triangle's ``b1 + b2 <= 1`` bound dropped; gradients are finite everywhere.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array
from jaxtyping import ArrayLike, Float, Int

from ..mathutil import cross, normalize
from .closest import closest_candidate
from .triangle import _mt

__all__ = ["intersect_quad", "intersect_quads", "quad_normal"]


def intersect_quad(
    o: Float[ArrayLike, " 3"],
    d: Float[ArrayLike, " 3"],
    corner: Float[ArrayLike, " 3"],
    e1: Float[ArrayLike, " 3"],
    e2: Float[ArrayLike, " 3"],
) -> tuple[Float[Array, ""], Float[Array, ""], Float[Array, ""]]:
    """Ray vs parallelogram ``corner + a e1 + b e2``.

    Args:
      o, d: (3,) ray origin and direction.
      corner, e1, e2: (3,) the corner and the two edge vectors.

    Returns:
      ``(t, a, b)``, each (): ``t > 0`` or ``+inf`` on a miss, and the hit's coordinates
      ``a, b`` in [0, 1] along ``e1, e2`` (0 on a miss).
    """
    o, d, corner, e1, e2 = (jnp.asarray(x) for x in (o, d, corner, e1, e2))
    t, a, b, ok = _mt(o, d, corner, e1, e2)
    hit = ok & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (t > 0)
    return jnp.where(hit, t, jnp.inf), jnp.where(hit, a, 0.0), jnp.where(hit, b, 0.0)


def quad_normal(e1: Float[ArrayLike, " 3"], e2: Float[ArrayLike, " 3"]) -> Float[Array, " 3"]:
    """Unit normal ``normalize(e1 x e2)`` (3,) of a quad (zero vector if degenerate)."""
    return normalize(cross(jnp.asarray(e1), jnp.asarray(e2)))


def intersect_quads(
    o: Float[ArrayLike, " 3"],
    d: Float[ArrayLike, " 3"],
    corners: Float[ArrayLike, "Q 3"],
    e1: Float[ArrayLike, "Q 3"],
    e2: Float[ArrayLike, "Q 3"],
) -> tuple[Float[Array, ""], Int[Array, ""]]:
    """Closest hit of one ray against ``Q`` quads (``Q`` may be 0).

    Returns ``(t, index)``: () float ``t`` (``+inf`` on a miss) and () int32 quad index (``-1`` on
    a miss). Ties go to the lowest index.
    """
    o, d, corners, e1, e2 = (jnp.asarray(x) for x in (o, d, corners, e1, e2))
    return closest_candidate(lambda k: intersect_quad(o, d, corners[k], e1[k], e2[k])[0], corners.shape[0], o)
