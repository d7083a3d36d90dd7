"""Every light of a scene as one distribution: emissive spheres, emissive triangles, the sky.

Items are laid out as ``[spheres | triangles | environment]``. One item is chosen per light
sample (next-event estimation), with probability proportional to its power (``"power"``) or
uniformly (``"uniform"``, for comparison), on stop-gradient values: a discrete choice carries no
derivative. Powers, in one unit so that kinds mix (luminance of the emitted radiance times):

- a sphere of radius r: ``4 pi^2 r^2`` (area ``4 pi r^2`` times ``pi``);
- a triangle of area A: ``pi A`` (two-sided emitters radiate from both faces; the same factor 2
  for every triangle, so it is left out);
- the environment: ``pi R^2`` times the integral of its radiance over the sphere, R the radius
  of the scene's bounding sphere (the power it sends through a disc that covers the scene).

The pdf of a light sample is the selection probability times the chosen light's solid-angle
pdf; :func:`emitter_pdf` and :func:`environment_radiance` give the same for a light that a
BSDF-sampled ray found, which is what multiple importance sampling weighs against.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jaxtyping import Float

from ..core.arrays import DeviceGeometry, DeviceMaterials
from ..core.hit import NONE, SPHERE, TRIANGLE, Hit
from ..mathutil import luminance, normalize, safe_div
from ..scene.types import LIGHT_SELECTIONS
from .environment import env_lookup, environment_power, sample_environment
from .sphere_light import cone_pdf, sample_cone
from .triangle_light import sample_triangle_point, triangle_area, triangle_solid_angle_pdf

__all__ = ["LIGHT_SELECTIONS", "LightSample", "LightTable", "emitter_pdf", "environment_radiance",
           "light_table", "sample_light", "shadow_target"]

SPHERE_LIGHT, TRIANGLE_LIGHT, ENV_LIGHT = 0, 1, 2


class LightTable(NamedTuple):
    """The lights and their selection probabilities (stop-gradient)."""

    sphere: Array  # (NS,) int32 sphere index of each sphere light
    tri: Array  # (NT,) int32 triangle index of each emissive triangle
    prob: Array  # (NS + NT + E,) selection probability of each item (E = 1 with a sky, else 0)
    cdf: Array  # (NS + NT + E,) cumulative of prob
    sphere_prob: Array  # (S,) selection probability of each sphere (0 if not a light)
    tri_prob: Array  # (T,) selection probability of each triangle (0 if not a light), or (0,)
    env_prob: Array  # () selection probability of the environment (0 without one)

    @property
    def n_items(self) -> int:
        """NS + NT + E, the number of items a light sample chooses from."""
        return int(self.prob.shape[0])


def light_table(mats: DeviceMaterials, geo: DeviceGeometry, light_spheres: Array,
                select: str = "power") -> LightTable:
    """The scene's lights: spheres ``light_spheres`` (NS,), ``geo.light_tris``, ``geo.env``."""
    if select not in LIGHT_SELECTIONS:
        raise ValueError(f"light selection must be one of {LIGHT_SELECTIONS} (got {select!r})")
    mats = jax.lax.stop_gradient(mats)
    r = geo.sphere_radius[light_spheres]
    powers = [luminance(mats.emission[geo.sphere_material[light_spheres]]) * (4.0 * math.pi ** 2) * r * r]
    tris = geo.light_tris
    if tris.shape[0] > 0:
        em = mats.emission[geo.tri_material[tris]]
        powers.append(luminance(em) * math.pi * triangle_area(geo.tri_vertices[tris]))
    if geo.env is not None:
        powers.append(environment_power(geo.env, mats.emission[geo.env.material])[None])
    power = jnp.maximum(jnp.concatenate(powers), 0.0)
    if select == "uniform":
        power = jnp.ones_like(power)
    prob = safe_div(power, jnp.sum(power))
    ns, nt = light_spheres.shape[0], tris.shape[0]
    sphere_prob = jnp.zeros(geo.sphere_radius.shape[0], jnp.float32).at[light_spheres].set(prob[:ns])
    if nt > 0:
        tri_prob = jnp.zeros(geo.tri_vertices.shape[0], jnp.float32).at[tris].set(prob[ns:ns + nt])
    else:
        tri_prob = jnp.zeros(0, jnp.float32)
    env_prob = prob[ns + nt] if geo.env is not None else jnp.float32(0.0)
    return LightTable(light_spheres, tris, prob, jnp.cumsum(prob), sphere_prob, tri_prob, env_prob)


class LightSample(NamedTuple):
    """One light sample from a shading point."""

    direction: Array  # (3,) unit, toward the light
    pdf: Array  # () selection probability times the solid-angle pdf
    radiance: Array  # (3,) emitted radiance along -direction
    kind: Array  # () int32 SPHERE_LIGHT, TRIANGLE_LIGHT or ENV_LIGHT
    target: Array  # () int32 sphere or triangle index that a shadow ray must hit (-1: the sky)
    frame_branch: Array  # () bool: which tangent frame the cone sampler used (sphere lights)


def sample_light(lights: LightTable, mats: DeviceMaterials, geo: DeviceGeometry, p: Float[Array, " 3"],
                 u: Float[Array, " 4"]) -> LightSample:
    """Choose a light with ``u[0]`` and a direction toward it from ``p`` with ``u[1:]``.

    The uniform left over inside the chosen item's slice of ``u[0]`` serves as the
    environment's fourth random number (it is uniform and independent of the choice)."""
    ns, nt = lights.sphere.shape[0], lights.tri.shape[0]
    n = lights.n_items
    j = jnp.minimum(jnp.searchsorted(lights.cdf, u[0], side="right"), n - 1)
    lo = jnp.where(j > 0, lights.cdf[jnp.maximum(j - 1, 0)], 0.0)
    u_rest = jnp.clip(safe_div(u[0] - lo, lights.prob[j]), 0.0, 1.0 - 2.0 ** -24)
    select_p = lights.prob[j]
    cands: list[tuple[Array, Array, Array, Array, int, Array]] = []  # (is, dir, pdf, le, kind, target)
    branch = jnp.asarray(False)
    if ns > 0:
        li = lights.sphere[jnp.clip(j, 0, ns - 1)]
        c, r = geo.sphere_center[li], geo.sphere_radius[li]
        w, pdf = sample_cone(p, c, r, u[1:3])
        branch = (j < ns) & ((c - p)[2] >= 0.0)
        le = mats.emission[geo.sphere_material[li]]
        cands.append((j < ns, w, pdf, le, SPHERE_LIGHT, li))
    if nt > 0:
        ti = lights.tri[jnp.clip(j - ns, 0, nt - 1)]
        verts = geo.tri_vertices[ti]
        y = sample_triangle_point(verts, u[1:3])
        w = normalize(y - p)
        pdf = triangle_solid_angle_pdf(p, y, verts)
        le = mats.emission[geo.tri_material[ti]]
        cands.append(((j >= ns) & (j < ns + nt), w, pdf, le, TRIANGLE_LIGHT, ti))
    if geo.env is not None:
        w = sample_environment(geo.env, jnp.stack([u[1], u[2], u[3], u_rest]))
        le, pdf, _ = env_lookup(geo.env, mats.emission[geo.env.material], w)
        cands.append((j == n - 1, w, pdf, le, ENV_LIGHT, jnp.int32(-1)))
    d, pdf, le, last_kind, last_target = cands[-1][1:]
    kind, target = jnp.int32(last_kind), jnp.asarray(last_target, jnp.int32)
    for is_it, w_c, p_c, le_c, k_c, t_c in cands[-2::-1]:
        d = jnp.where(is_it, w_c, d)
        pdf = jnp.where(is_it, p_c, pdf)
        le = jnp.where(is_it, le_c, le)
        kind = jnp.where(is_it, k_c, kind)
        target = jnp.where(is_it, t_c, target)
    return LightSample(d, select_p * pdf, le, kind, target, branch)


def shadow_target(sample: LightSample) -> tuple[Array, Array]:
    """The primitive a shadow ray along ``sample.direction`` must reach first, as a hit's
    ``(kind, prim)``: the sampled sphere or triangle, or ``(NONE, -1)`` (nothing) for the sky."""
    kind = jnp.where(sample.kind == SPHERE_LIGHT, SPHERE, jnp.where(sample.kind == TRIANGLE_LIGHT, TRIANGLE, NONE))
    return kind.astype(jnp.int32), jnp.where(sample.kind == ENV_LIGHT, -1, sample.target).astype(jnp.int32)


def emitter_pdf(lights: LightTable, geo: DeviceGeometry, prev_p: Float[Array, " 3"], hit: Hit) -> tuple[Array, Array]:
    """(is a light, pdf) of light sampling from ``prev_p`` producing the emitter ``hit`` found by a
    BSDF-sampled ray: selection probability times solid-angle pdf (0 where it is no light)."""
    is_light = jnp.asarray(False)
    pdf = jnp.float32(0.0)
    if geo.sphere_center.shape[0] > 0 and lights.sphere.shape[0] > 0:
        si = jnp.maximum(hit.prim, 0)
        on = (hit.kind == SPHERE) & (lights.sphere_prob[si] > 0.0)
        p_s = lights.sphere_prob[si] * cone_pdf(prev_p, geo.sphere_center[si], geo.sphere_radius[si])
        is_light, pdf = on, jnp.where(on, p_s, pdf)
    if lights.tri.shape[0] > 0:
        ti = jnp.maximum(hit.prim, 0)
        on = (hit.kind == TRIANGLE) & (lights.tri_prob[ti] > 0.0)
        p_t = lights.tri_prob[ti] * triangle_solid_angle_pdf(prev_p, hit.p, geo.tri_vertices[ti])
        is_light, pdf = is_light | on, jnp.where(on, p_t, pdf)
    return is_light, pdf


def environment_radiance(lights: LightTable, mats: DeviceMaterials, geo: DeviceGeometry,
                         d: Float[Array, " 3"]) -> tuple[Array, Array, Array]:
    """For a ray that escaped along ``d``: the sky's radiance (3,), the pdf of light sampling
    drawing ``d`` (selection probability included) and the texel's flat index. Only for a
    scene with an environment."""
    env = geo.env
    assert env is not None, "environment_radiance: the scene has no environment"
    le, pdf, texel = env_lookup(env, mats.emission[env.material], d)
    return le, lights.env_prob * pdf, texel
