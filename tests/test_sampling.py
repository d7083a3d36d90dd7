"""Chi-square tests of the light and microfacet samplers against their pdfs (see chi2util)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import pytest
from chi2util import run_chi2

from glasspt.bsdf import ndf
from glasspt.lights import cone_pdf, sample_cone
from glasspt.mathutil import dot, to_world

AXIS = jnp.array([1.0, 0.0, 0.0], jnp.float32)  # on the chi-square grid's equator
ORIGIN = jnp.zeros(3, jnp.float32)
SIGNIFICANCE = 1e-3  # per test; about ten tests, so a correct sampler fails this file < 1%


@pytest.mark.parametrize("distance,radius", [(2.0, 1.0), (5.0, 1.0), (0.5, 1.0)],
                         ids=["wide-cone", "narrow-cone", "inside"])
def test_cone_sampling_matches_pdf(distance, radius):
    center = AXIS * distance
    r = jnp.float32(radius)
    sin_max = min(1.0, radius / distance)
    cos_max = math.sqrt(1.0 - sin_max**2) if distance > radius else -1.0

    @jax.jit
    def sampler(u):
        d, p = jax.vmap(lambda uu: sample_cone(ORIGIN, center, r, uu[:2]))(u)
        return d, p

    @jax.jit
    def pdf(dirs):
        inside_cone = dot(dirs, AXIS) >= cos_max
        return jnp.where(inside_cone, jax.vmap(lambda _: cone_pdf(ORIGIN, center, r))(dirs), 0.0)

    # The cone's edge is a discontinuity ~10 bins around for the narrow cone: a finer grid and
    # 30x30 quadrature points per bin keep the expected counts' error below the Poisson noise.
    pval, integral, stat, dof = run_chi2(sampler, pdf, n=300_000, nz=64, nphi=128, sub=30)
    assert abs(integral - 1.0) < 5e-3, integral  # the cone pdf is normalised (quadrature error)
    assert pval > SIGNIFICANCE, (stat, dof, pval)


def test_cone_directions_hit_the_sphere():
    center, r = AXIS * 3.0, jnp.float32(0.7)
    u = jax.random.uniform(jax.random.PRNGKey(0), (10000, 2))
    d, _ = jax.vmap(lambda uu: sample_cone(ORIGIN, center, r, uu))(u)
    # distance from the sphere centre to each ray's line must be <= r
    proj = dot(d, center)[:, None] * d
    miss = jnp.linalg.norm(center - proj, axis=1) - r
    assert float(miss.max()) < 1e-5


@pytest.mark.parametrize("kind", ["phong", "beckmann", "ggx"])
@pytest.mark.parametrize("alpha", [2.0, 50.0])
def test_ndf_direction_sampling_matches_pdf(kind, alpha):
    """Microfacet normals sampled with density D(m) cos(theta_m) about the normal."""
    a = jnp.float32(alpha)

    @jax.jit
    def sampler(u):
        def one(uu):
            c, s = ndf.sample_cos_theta(uu[0], a, kind)
            phi = 2.0 * math.pi * uu[1]
            m = to_world(jnp.stack([s * jnp.cos(phi), s * jnp.sin(phi), c]), AXIS)
            return m, ndf.distribution(c, a, kind) * c
        return jax.vmap(one)(u)

    @jax.jit
    def pdf(dirs):
        c = dot(dirs, AXIS)
        return jnp.where(c > 0, ndf.distribution(c, a, kind) * c, 0.0)

    pval, integral, stat, dof = run_chi2(sampler, pdf, n=300_000)
    assert abs(integral - 1.0) < 5e-3, integral
    assert pval > SIGNIFICANCE, (stat, dof, pval)
