"""The side rule where shading and geometric normals disagree (``BsdfConfig.side_normal``).

``"geometric"`` takes a surface's side from the geometric normal and drops a direction on the
wrong geometric side for its lobe; ``"shading"`` (Mitsuba 3's convention) takes it from the
shading normal alone. Both must be exact samplers of their own pdf (the chi-square harness of
tests/chi2util.py, at the same family-wise 1% level as tests/test_bsdf.py), and the two must be
the same function where the normals agree.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from chi2util import run_chi2
from test_bsdf import direction, material

from glasspt import bsdf
from glasspt.bsdf.bsdf import BsdfConfig

NG = jnp.array([1.0, 0.0, 0.0], jnp.float32)  # test_bsdf's N_UP: on the chi-square grid's equator
TILT = math.radians(20.0)  # the shading normal, turned 20 degrees from NG toward +y
NS = jnp.array([math.cos(TILT), math.sin(TILT), 0.0], jnp.float32)
RULES = [BsdfConfig(side_normal="geometric"), BsdfConfig(side_normal="shading")]


@partial(jax.jit, static_argnums=(3, 4))
def _sample(v, mat, u, cfg, ns_is_ng=False):
    ns = NG if ns_is_ng else NS
    s = jax.vmap(lambda uu: bsdf.sample(v, NG, ns, mat, uu, cfg))(u)
    return s.direction, s.pdf, s.f


@partial(jax.jit, static_argnums=(3, 4))
def _pdf(v, mat, dirs, cfg, ns_is_ng=False):
    ns = NG if ns_is_ng else NS
    return jax.vmap(lambda d: bsdf.pdf(v, d, NG, ns, mat, cfg))(dirs)


CASES = [
    # (theta_V from NG, phi_V, inside, material kwargs)
    (30.0, 180.0, False, {}),                    # rough glass from outside, 50 degrees from NS
    (30.0, 0.0, True, {}),                       # from inside
    (80.0, 180.0, False, {"alpha": 10.0}),       # outside by NG, inside by NS (100 degrees from it)
    (60.0, 180.0, False, {"Kd": 0.4, "Ks": 0.5, "Kt": 0.0}),  # opaque: diffuse and glossy
]
ALPHA_FAMILY = 0.01 / (len(CASES) * len(RULES))


@pytest.mark.parametrize("cfg", RULES, ids=lambda c: c.side_normal)
@pytest.mark.parametrize("case", CASES, ids=lambda c: f"th{c[0]:.0f}ph{c[1]:.0f}{'in' if c[2] else 'out'}")
def test_chi2_sampling_matches_pdf_with_tilted_shading_normal(case, cfg):
    th, ph, inside, kw = case
    v = direction(th, phi_deg=ph) * (-1.0 if inside else 1.0)
    mat = material(**kw)
    pval, integral, stat, dof = run_chi2(lambda u: _sample(v, mat, u, cfg)[:2], lambda d: _pdf(v, mat, d, cfg),
                                         n=400_000)
    assert integral <= 1.0 + 5e-3, f"pdf integrates to {integral}"
    assert pval > ALPHA_FAMILY, f"chi2={stat:.1f} dof={dof} p={pval:.2e}"


def test_shading_rule_keeps_what_the_geometric_rule_drops():
    """Where V is outside by the geometric normal but inside by the shading normal, the geometric
    rule has no valid direction at all; the shading rule samples one in most draws (the rest are
    microfacets facing away from V, which grazes them)."""
    v, mat = direction(80.0, phi_deg=180.0), material(alpha=10.0)
    u = jax.random.uniform(jax.random.PRNGKey(1), (4096, 3))
    valid = {c.side_normal: float(np.mean(np.asarray(_sample(v, mat, u, c)[1]) > 0.0)) for c in RULES}
    assert valid["geometric"] == 0.0
    assert valid["shading"] > 0.5


@pytest.mark.parametrize("inside", [False, True])
def test_rules_agree_exactly_where_the_normals_agree(inside):
    """Flat shading (NS = NG): the same samples, pdfs and values, bit for bit."""
    mat = material(Kd=0.1, alpha=30.0, Kt=0.8, ior=1.4)
    u = jax.random.uniform(jax.random.PRNGKey(2), (2048, 3))
    for th, ph in [(10.0, 0.0), (50.0, 90.0), (85.0, 200.0)]:
        v = direction(th, phi_deg=ph) * (-1.0 if inside else 1.0)
        a, b = (_sample(v, mat, u, c, True) for c in RULES)
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        pa, pb = (_pdf(v, mat, a[0], c, True) for c in RULES)
        np.testing.assert_array_equal(np.asarray(pa), np.asarray(pb))
