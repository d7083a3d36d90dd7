"""Fresnel reflectance.

- Opaque materials: Schlick with F0 = Ks (an RGB colour), the previous chapter's model, under
  ``schlick`` (and under ``exact``, which names the dielectrics' model: an opaque lobe has no
  index to be exact with); ``none`` is no Fresnel at all, F = Ks at every angle (Mitsuba's
  ``roughconductor`` with ``material = "none"``).
- Dielectrics (any material with Kt > 0): F is a scalar that depends on the relative index,
  either Schlick with F0 = ((ior - 1)/(ior + 1))^2 evaluated at the cosine on the *less dense*
  side (TIR-aware: F = 1 beyond the critical angle), or the exact unpolarised dielectric
  Fresnel. The reflection lobe gets F, the transmission lobe (1 - F); both call the same function
  with the same arguments, so they always share it.

``cos_v`` is |V.m|, the cosine between the direction on V's side and the (micro)normal;
``eta_v`` / ``eta_l`` are the indices on V's and L's side (:func:`glasspt.bsdf.eta.compute_eta`).
``kind`` is one model name or a tuple of them indexed by the material's ``which``, as in
:mod:`glasspt.bsdf.ndf`. A dielectric never has ``none`` (the scene loader refuses it).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from ..mathutil import safe_sqrt
from .ndf import kinds_of, pick

FRESNEL_KINDS = ("schlick", "exact", "none")


def schlick_colour(cos_v: Array, f0: Array) -> Array:
    """Schlick's approximation with an RGB F0 (opaque conductors and plastics); returns (3,)."""
    c = jnp.clip(cos_v, 0.0, 1.0)
    return f0 + (1.0 - f0) * (1.0 - c) ** 5


def cos_transmitted_sq(cos_v: Array, eta_v: Array, eta_l: Array) -> Array:
    """cos^2 of the refracted angle by Snell's law; negative means total internal reflection.

    This is the radicand ``r = 1 - eta^2 (1 - cos_v^2)`` with eta = eta_v / eta_l, the single test
    that the sampler, pdf and eval all use for TIR.
    """
    eta = eta_v / eta_l
    return 1.0 - eta * eta * (1.0 - cos_v * cos_v)


def opaque(cos_v: Array, f0: Array, kind: str | tuple[str, ...], which: Array | int = 0) -> Array:
    """(3,) Fresnel reflectance of an opaque specular lobe of colour ``f0`` (= Ks)."""
    return pick(which, [f0 + 0.0 * cos_v if k == "none" else schlick_colour(cos_v, f0) for k in kinds_of(kind)])


def dielectric(cos_v: Array, eta_v: Array, eta_l: Array, kind: str | tuple[str, ...], which: Array | int = 0
               ) -> Array:
    """Scalar Fresnel reflectance of a dielectric interface, 1 under total internal reflection."""
    kinds = tuple("schlick" if k == "none" else k for k in kinds_of(kind))
    return pick(which, [_dielectric(cos_v, eta_v, eta_l, k) for k in kinds])


def _dielectric(cos_v: Array, eta_v: Array, eta_l: Array, kind: str) -> Array:
    c = jnp.clip(jnp.abs(cos_v), 0.0, 1.0)
    r = cos_transmitted_sq(c, eta_v, eta_l)
    tir = r < 0.0
    cos_t = safe_sqrt(r)
    if kind == "schlick":
        f0 = ((eta_l - eta_v) / (eta_l + eta_v)) ** 2
        # The cosine on the less dense side: V's when entering, the refracted one when leaving.
        c_outer = jnp.where(eta_v <= eta_l, c, cos_t)
        f = f0 + (1.0 - f0) * (1.0 - c_outer) ** 5
    elif kind == "exact":
        rs_num = eta_v * c - eta_l * cos_t
        rs_den = eta_v * c + eta_l * cos_t
        rp_num = eta_l * c - eta_v * cos_t
        rp_den = eta_l * c + eta_v * cos_t
        rs = rs_num / jnp.where(rs_den > 0.0, rs_den, 1.0)
        rp = rp_num / jnp.where(rp_den > 0.0, rp_den, 1.0)
        f = 0.5 * (rs * rs + rp * rp)
    else:
        raise ValueError(f"unknown Fresnel model {kind!r}")
    return jnp.where(tir, 1.0, jnp.clip(f, 0.0, 1.0))
