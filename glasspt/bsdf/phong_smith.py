"""Smith masking G1 of the Phong distribution itself, tabulated.

Walter et al. (2007) give the Phong lobe the rational G1 of the equivalent Beckmann lobe. That is
accurate for sharp lobes, but a low exponent (alpha < ~20) has a different shape, and with
that G1 a rough Phong surface reflects more than it receives at grazing angles (albedo 1.06 at
80 degrees for alpha = 1). For any normalised D, Smith's G1 is exactly

    G1(v) = (v.n) / A(v),   A(v) = integral over m of D(m) max(0, v.m) dm,

the ratio of the surface's projected area to its microfacets' projected area toward v. For
Phong, A is a function of cos(theta_v) and alpha only. The integral over the azimuth of m is in
closed form, and the integral over theta_m is a quadrature on 1 - cos(theta_m) in log space
(exact to ~1e-6 for every alpha up to 1e4). The table is interpolated by bicubic Catmull-Rom
splines (continuous first derivatives, so autodiff and finite differences agree across its
nodes; typical error 2e-6, at most 2e-3 near alpha = 0), uniform in log(alpha + 2) and in
z = a / (1 + a), where a = sqrt(alpha/2 + 1) cot(theta_v) is Walter's variable: G1 is nearly a
function of a alone, so a uniform grid in z resolves the steep rise near grazing incidence
at every roughness. Above ``ALPHA_MAX`` the lobe is Beckmann-shaped, and Walter's approximation
(which agrees with the table to 1e-3 there) is used instead.
"""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp
import numpy as np
from jax import Array

from ..mathutil import safe_sqrt

ALPHA_MAX = 1e4
_N_ALPHA = 48
_N_Z = 65
_LOG_A0 = math.log(2.0)
_LOG_A1 = math.log(ALPHA_MAX + 2.0)


def projected_area(cos_v: np.ndarray, alpha: float) -> np.ndarray:
    """A(v) for Phong exponent ``alpha`` at the cosines ``cos_v`` (float64 numpy)."""
    x = np.logspace(-14, 0, 6000)  # 1 - cos(theta_m)
    c = 1.0 - x
    s = np.sqrt(x * (2.0 - x))
    d = (alpha + 2.0) / (2.0 * math.pi) * np.exp(alpha * np.log(np.maximum(c, 1e-300)))
    cv = np.asarray(cos_v, np.float64)[:, None]
    a = np.sqrt(np.maximum(0.0, 1.0 - cv * cv)) * s  # v.m = a cos(phi) + b
    b = cv * c
    with np.errstate(divide="ignore", invalid="ignore"):
        phi0 = np.arccos(np.clip(-b / np.where(a > 0, a, 1.0), -1.0, 1.0))
    ring = np.where(b >= a, 2.0 * math.pi * b, 2.0 * (b * phi0 + a * np.sin(phi0)))
    f = d * ring * x  # integrand per unit log(x)
    lx = np.log(x)
    return np.sum(0.5 * (f[:, 1:] + f[:, :-1]) * np.diff(lx), axis=1)


def _k(alpha):
    return np.sqrt(0.5 * alpha + 1.0)


@functools.lru_cache(maxsize=1)
def g1_table() -> np.ndarray:
    """(N_ALPHA, N_Z) float32: G1 at log(alpha + 2) uniform in [log 2, log(ALPHA_MAX + 2)] and
    z = a / (1 + a) uniform in [0, 1]. Computed once per process (under a second)."""
    z = np.linspace(0.0, 1.0, _N_Z)
    rows = []
    for la in np.linspace(_LOG_A0, _LOG_A1, _N_ALPHA):
        alpha = math.exp(la) - 2.0
        # z = a / (1 + a), a = k cot(theta): cos = z / sqrt(z^2 + k^2 (1 - z)^2)
        cos_v = z / np.sqrt(z * z + (_k(alpha) * (1.0 - z)) ** 2)
        area = projected_area(cos_v, alpha)
        rows.append(np.where(area > 0, cos_v / np.maximum(area, 1e-300), 1.0))
    return np.clip(np.array(rows), 0.0, 1.0).astype(np.float32)


@functools.lru_cache(maxsize=1)
def _padded_table() -> np.ndarray:
    """:func:`g1_table` with one ghost node on every side, extrapolated linearly."""
    t = g1_table().astype(np.float64)
    t = np.concatenate([2 * t[:1] - t[1:2], t, 2 * t[-1:] - t[-2:-1]], axis=0)
    t = np.concatenate([2 * t[:, :1] - t[:, 1:2], t, 2 * t[:, -1:] - t[:, -2:-1]], axis=1)
    return t.astype(np.float32)


def _catmull_rom(u: Array, n: int) -> tuple[Array, Array]:
    """Indices (4,) into a grid of ``n`` nodes and Catmull-Rom weights (4,) at coordinate ``u``
    (in node units). The spline has a continuous first derivative, so derivatives of G1 have no
    jumps at the nodes (a linear table's kinks make finite differences across a node disagree
    with autodiff)."""
    i0 = jnp.clip(jnp.floor(u), 0, n - 2).astype(jnp.int32)
    t = jnp.clip(u - i0, 0.0, 1.0)
    t2, t3 = t * t, t * t * t
    w = 0.5 * jnp.stack([-t3 + 2.0 * t2 - t, 3.0 * t3 - 5.0 * t2 + 2.0, -3.0 * t3 + 4.0 * t2 + t, t3 - t2])
    return i0 + jnp.arange(4), w  # rows i0 - 1 .. i0 + 2 of the padded table


def phong_g1(cos_v: Array, alpha: Array) -> Array:
    """Tabulated Smith G1 of the Phong NDF for |cos_v| in [0, 1] and alpha in [0, ALPHA_MAX]
    (bicubic Catmull-Rom interpolation of :func:`g1_table`; broadcasts over its arguments)."""
    return _phong_g1_vectorized(cos_v, alpha)


def _phong_g1_one(cos_v: Array, alpha: Array) -> Array:
    table = jnp.asarray(_padded_table())
    alpha = jnp.clip(alpha, 0.0, ALPHA_MAX)
    u = (jnp.log(alpha + 2.0) - _LOG_A0) / (_LOG_A1 - _LOG_A0) * (_N_ALPHA - 1)
    c = jnp.clip(jnp.abs(cos_v), 0.0, 1.0)
    sin_v = safe_sqrt(1.0 - c * c)
    # z = a / (1 + a) with a = k cos / sin, written as k cos / (sin + k cos): no division by 0.
    kc = jnp.sqrt(0.5 * alpha + 1.0) * c
    z = kc / (sin_v + kc + 1e-30)
    ia, wa = _catmull_rom(u, _N_ALPHA)
    iz, wz = _catmull_rom(z * (_N_Z - 1), _N_Z)
    patch = table[ia[:, None], iz[None, :]]  # (4, 4)
    return jnp.sum(wa[:, None] * patch * wz[None, :])


_phong_g1_vectorized = jnp.vectorize(_phong_g1_one)
