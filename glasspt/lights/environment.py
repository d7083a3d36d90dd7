"""An environment map: an equirectangular radiance image as a light at infinity.

Directions (convention of this module and of the scene file):

- the map's own frame has +y up (the zenith is row 0's top edge, the nadir the last row's
  bottom edge); the scene's ``rotate`` turns it: ``d_world = R @ d_map`` with ``R`` built as for
  meshes (degrees, X then Y then Z);
- a map direction ``(x, y, z)`` has polar angle ``theta = acos(y)`` in [0, pi] and azimuth
  ``phi = atan2(x, -z)`` in [-pi, pi); texel ``(row, col)`` of an ``H x 2H`` map covers
  ``theta`` in ``[pi row / H, pi (row + 1) / H]`` and ``phi`` in
  ``[-pi + 2 pi col / W, -pi + 2 pi (col + 1) / W]``, so the image's centre column looks along -z;
- radiance is piecewise constant per texel (nearest lookup) times the material row's
  ``emission`` (the scene's ``scale``), so the derivative in the scale is exact.

Sampling: a texel is drawn with probability proportional to its luminance times its solid angle
``(2 pi / W) (cos theta_top - cos theta_bottom)`` (the sin(theta) weight integrated over the
row), from a 2D table: the marginal CDF over rows, then the CDF within the chosen row. Inside the
texel the direction is uniform in (cos theta, phi), i.e. uniform in solid angle, so the pdf per
steradian is piecewise constant, ``P(texel) / solid_angle(texel)``, and integrates to exactly 1.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jaxtyping import Float

from ..core.arrays import DeviceEnvironment
from ..mathutil import luminance, safe_sqrt

__all__ = ["DeviceEnvironment", "build_environment", "env_lookup", "environment_power",
           "sample_environment", "texel_solid_angles"]


def texel_solid_angles(height: int, width: int) -> np.ndarray:
    """(H, W) float64 solid angle of each texel; they sum to 4 pi."""
    theta = np.pi * np.arange(height + 1) / height
    band = np.cos(theta[:-1]) - np.cos(theta[1:])
    return np.repeat((2.0 * np.pi / width) * band[:, None], width, axis=1)


def build_environment(texture: np.ndarray, rotation: np.ndarray, material: int,
                      scene_radius: float) -> DeviceEnvironment:
    """Sampling tables for an (H, W, 3) non-negative radiance image (host side, float64 sums).

    ``rotation`` (3, 3) maps map directions to world directions. The image must have some
    positive texel (the scene loader checks it)."""
    tex = np.asarray(texture, np.float64)
    h, w = tex.shape[:2]
    omega = texel_solid_angles(h, w)
    lum = 0.2126 * tex[..., 0] + 0.7152 * tex[..., 1] + 0.0722 * tex[..., 2]
    mass = lum * omega
    total = mass.sum()
    row_mass = mass.sum(axis=1)
    row_cdf = np.cumsum(row_mass) / total
    row_cdf[-1] = 1.0
    col_cdf = np.cumsum(mass, axis=1) / np.where(row_mass > 0, row_mass, 1.0)[:, None]
    col_cdf[row_mass > 0, -1] = 1.0
    texel_pdf = lum / total
    integral = (tex * omega[..., None]).sum(axis=(0, 1))
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return DeviceEnvironment(f(tex), f(row_cdf), f(col_cdf), f(texel_pdf), f(rotation),
                             jnp.asarray(material, jnp.int32), f(integral), f(scene_radius))


def _texel_of(env: DeviceEnvironment, d_world: Array) -> tuple[Array, Array]:
    """(row, col) int32 of the texel a world direction falls in (no derivative: the lookup is
    piecewise constant, and acos has an infinite slope at the poles)."""
    h, w = env.texture.shape[:2]
    d = jax.lax.stop_gradient(d_world) @ env.rotation  # R^T d
    theta = jnp.arccos(jnp.clip(d[1], -1.0, 1.0))
    phi = jnp.arctan2(d[0], -d[2])
    row = jnp.clip(jnp.floor(theta * (h / math.pi)), 0, h - 1).astype(jnp.int32)
    col = jnp.clip(jnp.floor((phi + math.pi) * (w / (2.0 * math.pi))), 0, w - 1).astype(jnp.int32)
    return row, col


def env_lookup(env: DeviceEnvironment, scale: Float[Array, " 3"],
               d_world: Float[Array, " 3"]) -> tuple[Array, Array, Array]:
    """Radiance (3,) arriving from direction ``d_world`` (unit, pointing away from the scene),
    the pdf per steradian of :func:`sample_environment` drawing it, and the texel's flat index
    ``row * W + col`` (int32)."""
    row, col = _texel_of(env, d_world)
    return env.texture[row, col] * scale, env.texel_pdf[row, col], row * env.texture.shape[1] + col


def sample_environment(env: DeviceEnvironment, u: Float[Array, " 4"]) -> Array:
    """A unit world direction drawn with the pdf of :func:`env_lookup`; ``u`` four uniforms
    (row, column, position in cos theta, position in phi)."""
    h, w = env.texture.shape[:2]
    row = jnp.minimum(jnp.searchsorted(env.row_cdf, u[0], side="right"), h - 1)
    col = jnp.minimum(jnp.searchsorted(env.col_cdf[row], u[1], side="right"), w - 1)
    z_top = jnp.cos(row * (math.pi / h))
    z_bottom = jnp.cos((row + 1) * (math.pi / h))
    y = z_top + u[2] * (z_bottom - z_top)
    phi = -math.pi + (col + u[3]) * (2.0 * math.pi / w)
    s = safe_sqrt(1.0 - y * y)  # y = 1 exactly at the pole: no sqrt(0) in forward mode
    d_map = jnp.stack([s * jnp.sin(phi), y, -s * jnp.cos(phi)])
    return env.rotation @ d_map


def environment_power(env: DeviceEnvironment, scale: Float[Array, " 3"]) -> Array:
    """Power (luminance) the map sends into the scene's bounding sphere, pi R^2 integral of L:
    the same unit as the other lights' powers, so selection by power can mix them."""
    return math.pi * env.scene_radius ** 2 * luminance(env.integral * scale)
