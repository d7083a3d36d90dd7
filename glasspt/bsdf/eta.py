"""Which side of a surface a direction is on, and the refractive indices on either side."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from ..mathutil import dot


def compute_eta(v: Array, n: Array, ior: Array) -> tuple[Array, Array]:
    """Indices ``(eta_v, eta_l)`` on V's side and on the opposite side of the surface.

    ``v`` points back toward the previous path vertex, ``n`` is the outward geometric normal.
    V.N > 0 means V is outside (in air, index 1) so a refracted L lies in the material
    (index ``ior``); otherwise the reverse. Sampler, pdf and eval all call this one function.
    """
    outside = dot(v, n) > 0.0
    one = jnp.ones_like(ior)
    return jnp.where(outside, one, ior), jnp.where(outside, ior, one)
