"""Which side of a surface a direction is on, and the refractive indices on either side."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from ..mathutil import dot

INDEX_MATCHED = 1e-3
"""An interface whose ``|ior - 1|`` is below this is *index-matched* (:func:`index_matched`).

Refraction through it bends a ray by at most about ``|ior - 1| tan(theta_m)``: the transmission
lobe is a spike around ``-v`` for any roughness. Its generalised half vector
``eta_v v + eta_l l`` is then a difference of two nearly opposite unit vectors, about
``|ior - 1|`` long, so the float32 rounding of ``v`` and ``l`` (6e-8) turns its direction by
``~1e-7 / |ior - 1|`` rad. At the vertex where issue 19's soak first met a NaN tangent (ior
0.99996, alpha 5.45e7) the vector is 7.1e-5 long and comes out 1.7e-3 rad off the sampled
microfacet, 12 lobe widths: the BSDF value and pdf of the refraction, ~1e15 at the true half
vector, came out 0 (a lost sample) or ~1e-20, depending on rounding, and the forward-mode
derivative of their ratio, ``-f pdf' / pdf^2``, overflowed. At ``ior`` = 1 exactly, half to
three quarters of the refractions of near-smooth glass were lost. No failure was found from
``|ior - 1|`` = 1e-4 on; the threshold is ten times that. Below it the BSDF treats the
refraction lobe as a delta (see :mod:`glasspt.bsdf.bsdf`); at 1e-3 and beyond the direction
error is below 1e-4 rad and the general formulas are used unchanged (an ordinary glass renders
to the same bits)."""


def index_matched(ior: Array) -> Array:
    """Whether an interface of relative index ``ior`` counts as index-matched: ``|ior - 1|`` below
    :data:`INDEX_MATCHED` (``ior`` = 1 exactly, no interface at all, included)."""
    return jnp.abs(ior - 1.0) < INDEX_MATCHED


def compute_eta(v: Array, n: Array, ior: Array) -> tuple[Array, Array]:
    """Indices ``(eta_v, eta_l)`` on V's side and on the opposite side of the surface.

    ``v`` points back toward the previous path vertex, ``n`` is the outward geometric normal.
    V.N > 0 means V is outside (in air, index 1) so a refracted L lies in the material
    (index ``ior``); otherwise the reverse. Sampler, pdf and eval all call this one function.
    """
    outside = dot(v, n) > 0.0
    one = jnp.ones_like(ior)
    return jnp.where(outside, one, ior), jnp.where(outside, ior, one)
