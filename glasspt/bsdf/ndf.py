"""Microfacet normal distributions: Phong (default), Beckmann and GGX (Walter et al. 2007).

Every material stores one roughness number, the Phong exponent ``alpha`` (0 = rough, 1e4 and
more = near-smooth). Beckmann and GGX use the width ``a = sqrt(2 / (alpha + 2))``, the mapping
under which Beckmann matches Phong; that is how glasspt's scenes are compared with renderers that
only offer Beckmann or GGX.

All functions take ``cos_m`` = cos(theta_m), the cosine between the microfacet normal m and the
macro normal n (m and n on the same side, cos_m > 0 where D is non-zero). The microfacet pdf is
``D(m) cos_m`` in solid angle around n, so sampling and density agree by construction.

``kind`` is one NDF name (every material has it; static) or a tuple of names, of which the
material's ``which`` (an int32 index into the tuple) is chosen per evaluation (scenes whose
materials differ in NDF: each named NDF is evaluated and one kept).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jax import Array

from ..mathutil import safe_div, safe_log, safe_sqrt
from . import phong_smith

NDF_KINDS = ("phong", "beckmann", "ggx")


def kinds_of(kind: str | tuple[str, ...]) -> tuple[str, ...]:
    """The model names a ``kind`` argument stands for (one name, or the tuple itself)."""
    return (kind,) if isinstance(kind, str) else tuple(kind)


def pick(which: Array | int, values: list) -> Array:
    """``values[which]`` for a traced index (all values computed; the one chosen kept)."""
    out = values[-1]
    for k in range(len(values) - 2, -1, -1):
        out = jnp.where(jnp.asarray(which) == k, values[k], out)
    return out


def width(alpha: Array) -> Array:
    """Beckmann/GGX width equivalent to the Phong exponent ``alpha``."""
    return jnp.sqrt(2.0 / (alpha + 2.0))


def _tan2(cos_m: Array) -> Array:
    c = jnp.clip(cos_m, 1e-12, 1.0)
    return safe_div((1.0 - c) * (1.0 + c), c * c)


def distribution(cos_m: Array, alpha: Array, kind: str | tuple[str, ...], which: Array | int = 0) -> Array:
    """D(m) in 1/sr, zero for cos_m <= 0. Normalised: integral of D(m) cos_m dm = 1."""
    return pick(which, [_distribution(cos_m, alpha, k) for k in kinds_of(kind)])


def _distribution(cos_m: Array, alpha: Array, kind: str) -> Array:
    up = cos_m > 0.0
    c = jnp.where(up, cos_m, 1.0)
    if kind == "phong":
        d = (alpha + 2.0) / (2.0 * math.pi) * jnp.exp(alpha * safe_log(c))
    elif kind == "beckmann":
        d = _beckmann(c, width(alpha) ** 2)
    elif kind == "ggx":
        # c^4 (a2 + tan^2)^2 written as (a2 c^2 + sin^2)^2: no c^4 to underflow near cos_m = 0.
        a2 = width(alpha) ** 2
        d = a2 / (math.pi * (a2 * c * c + (1.0 - c) * (1.0 + c)) ** 2)
    else:
        raise ValueError(f"unknown NDF {kind!r}")
    return jnp.where(up, d, 0.0)


_BECKMANN_MAX_EXPONENT = 150.0  # beyond, D / D(peak) = exp(-e) (1 + e a2)^2 < 1e-60 (a2 <= 1)


def _beckmann(c: Array, a2: Array) -> Array:
    """Beckmann D = exp(-tan^2 / a2) / (pi a2 c^4) for c in (0, 1], as one exp (log c, not c^4,
    which underflows below c ~ 3e-10). Where tan^2 / a2 exceeds the largest exponent D is 0, and
    the formula is fed c = 1 there, so neither the value nor a derivative sees 0 / 0."""
    live = _tan2(c) < _BECKMANN_MAX_EXPONENT * a2
    c_live = jnp.where(live, c, 1.0)
    d = jnp.exp(-_tan2(c_live) / a2 - 4.0 * jnp.log(c_live)) / (math.pi * a2)
    return jnp.where(live, d, 0.0)


def sample_cos_theta(u: Array, alpha: Array, kind: str | tuple[str, ...], which: Array | int = 0
                     ) -> tuple[Array, Array]:
    """Sample theta_m with density D(m) cos_m; returns (cos, sin) computed without cancellation.

    ``u`` in [0, 1). For large Phong exponents ``1 - cos`` is formed with expm1 so that a
    near-smooth lobe (alpha = 1e6) still gives a usable sin(theta).
    """
    pairs = [_sample_cos_theta(u, alpha, k) for k in kinds_of(kind)]
    return pick(which, [c for c, _ in pairs]), pick(which, [s for _, s in pairs])


def _sample_cos_theta(u: Array, alpha: Array, kind: str) -> tuple[Array, Array]:
    u = jnp.clip(u, 0.0, 1.0 - 1e-7)
    if kind == "phong":
        # cos = (1-u)^(1/(alpha+2)); 1 - cos = -expm1(log(1-u)/(alpha+2))
        one_minus_c = -jnp.expm1(jnp.log1p(-u) / (alpha + 2.0))
    else:
        a2 = width(alpha) ** 2
        if kind == "beckmann":
            tan2 = -a2 * jnp.log1p(-u)
        elif kind == "ggx":
            tan2 = a2 * u / (1.0 - u)
        else:
            raise ValueError(f"unknown NDF {kind!r}")
        # cos = 1/sqrt(1+tan2); 1 - cos = tan2 / (sqrt(1+tan2) (1 + sqrt(1+tan2)))
        s = jnp.sqrt(1.0 + tan2)
        one_minus_c = tan2 / (s * (1.0 + s))
    cos = 1.0 - one_minus_c
    sin = safe_sqrt(one_minus_c * (2.0 - one_minus_c))
    return cos, sin


def smith_g1(cos_v: Array, cos_vm: Array, alpha: Array, kind: str | tuple[str, ...], which: Array | int = 0
             ) -> Array:
    """Smith masking G1(v, m): Phong's own, tabulated (:mod:`.phong_smith`; Walter's rational
    approximation above alpha = 1e4, where the lobe is Beckmann-shaped), Walter's rational
    approximation for Beckmann, exact for GGX.

    ``cos_v`` = v.n, ``cos_vm`` = v.m. Zero when v sees the back of m relative to n (chi+).
    """
    return pick(which, [_smith_g1(cos_v, cos_vm, alpha, k) for k in kinds_of(kind)])


def _smith_g1(cos_v: Array, cos_vm: Array, alpha: Array, kind: str) -> Array:
    chi = (cos_vm * cos_v) > 0.0
    c = jnp.clip(jnp.abs(cos_v), 1e-12, 1.0)
    tan_v = safe_sqrt(_tan2(c))
    if kind == "ggx":
        a2 = width(alpha) ** 2
        g = 2.0 / (1.0 + jnp.sqrt(1.0 + a2 * tan_v * tan_v))
    elif kind == "phong":
        g = jnp.where(alpha <= phong_smith.ALPHA_MAX, phong_smith.phong_g1(c, alpha),
                      _walter_rational(safe_div(jnp.sqrt(0.5 * alpha + 1.0), tan_v, eps=1e-30), tan_v))
    elif kind == "beckmann":
        g = _walter_rational(safe_div(1.0 / width(alpha), tan_v, eps=1e-30), tan_v)
    else:
        raise ValueError(f"unknown NDF {kind!r}")
    return jnp.where(chi, g, 0.0)


def _walter_rational(a: Array, tan_v: Array) -> Array:
    """Walter's rational fit of the Beckmann Smith G1 in a = 1 / (width tan(theta_v))."""
    a = jnp.where(tan_v > 1e-30, a, 1e30)
    rational = (3.535 * a + 2.181 * a * a) / (1.0 + 2.276 * a + 2.577 * a * a)
    return jnp.where(a < 1.6, rational, 1.0)
