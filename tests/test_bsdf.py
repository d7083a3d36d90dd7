"""BSDF: sampling against pdf (chi-square), energy, reciprocity, Snell and TIR, Fresnel."""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from chi2util import run_chi2

from glasspt import bsdf
from glasspt.bsdf import fresnel, ndf
from glasspt.bsdf.bsdf import BsdfConfig, SurfaceMaterial

# The normal lies on the grid's equator (x axis), where the chi-square grid (uniform in z, phi)
# resolves lobes evenly; lobes around the grid's poles would need far finer bins.
N_UP = jnp.array([1.0, 0.0, 0.0], jnp.float32)
CFG = BsdfConfig()


def material(Kd=0.0, Ks=1.0, alpha=20.0, Kt=1.0, ior=1.5) -> SurfaceMaterial:
    c = lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (3,))  # noqa: E731
    return SurfaceMaterial(c(Kd), c(Ks), jnp.float32(alpha), c(Kt), jnp.float32(ior))


def direction(theta_deg: float, inside: bool = False, phi_deg: float = 0.0) -> jnp.ndarray:
    """Unit vector at ``theta_deg`` from the normal N_UP (x axis), azimuth ``phi_deg`` from +y."""
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    v = jnp.array([math.cos(t), math.sin(t) * math.cos(p), math.sin(t) * math.sin(p)], jnp.float32)
    return -v if inside else v


@partial(jax.jit, static_argnums=3)
def _sample_batch(v, mat, u, cfg=CFG):
    s = jax.vmap(lambda uu: bsdf.sample(v, N_UP, N_UP, mat, uu, cfg))(u)
    return s.direction, s.pdf, s.f


@partial(jax.jit, static_argnums=3)
def _pdf_batch(v, mat, dirs, cfg=CFG):
    return jax.vmap(lambda l: bsdf.pdf(v, l, N_UP, N_UP, mat, cfg))(dirs)


SAMPLING = [BsdfConfig(dielectric_sampling="microfacet"), BsdfConfig(dielectric_sampling="macro")]


@jax.jit
def _eval_batch(v, mat, dirs):
    return jax.vmap(lambda l: bsdf.evaluate(v, l, N_UP, N_UP, mat, CFG))(dirs)


# Significance: 1% over the whole family of configurations (Bonferroni), so a correct sampler
# fails this test file with probability < 1%; a sampler/pdf mismatch of a few percent in any
# region with ~1000 expected samples gives p-values far below this level.
CHI2_CASES = [
    # (theta_V, inside, Kd, Ks, alpha, Kt, ior)
    (30.0, False, 0.0, 1.0, 20.0, 1.0, 1.5),   # rough glass from outside
    (30.0, True, 0.0, 1.0, 20.0, 1.0, 1.5),    # ... from inside, below the critical angle
    (40.0, True, 0.0, 1.0, 50.0, 1.0, 1.5),    # just below the critical angle (41.8 deg)
    (44.0, True, 0.0, 1.0, 50.0, 1.0, 1.5),    # just above: TIR fallback dominates
    (70.0, True, 0.0, 1.0, 8.0, 1.0, 1.25),    # far beyond the critical angle, very rough
    (60.0, False, 0.3, 1.0, 10.0, 0.5, 1.25),  # all three lobes
    (10.0, False, 0.5, 0.5, 30.0, 0.0, 1.0),   # opaque: diffuse + glossy
    (75.0, False, 0.0, 0.8, 40.0, 0.0, 1.0),   # opaque glossy at grazing incidence
    (20.0, True, 0.2, 1.0, 15.0, 0.9, 2.0),    # dense glass with a diffuse coat, inside
]
ALPHA_FAMILY = 0.01 / (len(CHI2_CASES) * len(SAMPLING))


@pytest.mark.parametrize("cfg", SAMPLING, ids=lambda c: c.dielectric_sampling)
@pytest.mark.parametrize("case", CHI2_CASES, ids=lambda c: f"th{c[0]:.0f}{'in' if c[1] else 'out'}a{c[4]:.0f}n{c[6]}")
def test_chi2_three_lobe_sampling_matches_pdf(case, cfg):
    """Both ways of sampling a dielectric (microfacet first, lobe at the macro normal first)."""
    th, inside, kd, ks, alpha, kt, ior = case
    v = direction(th, inside)
    mat = material(kd, ks, alpha, kt, ior)
    pval, integral, stat, dof = run_chi2(
        lambda u: _sample_batch(v, mat, u, cfg)[:2], lambda d: _pdf_batch(v, mat, d, cfg), n=400_000
    )
    assert integral <= 1.0 + 5e-3, f"pdf integrates to {integral}"
    assert pval > ALPHA_FAMILY, f"chi2={stat:.1f} dof={dof} p={pval:.2e}"


@pytest.mark.parametrize("cfg", SAMPLING, ids=lambda c: c.dielectric_sampling)
@pytest.mark.parametrize("inside", [True, False])
def test_sampled_pdf_equals_pdf_function(cfg, inside):
    """The pdf a sample reports is pdf() of its direction (microfacet-first sampling: the
    reflection probability at the sampled m equals the one at the direction's half vector), and
    f is evaluate() of it."""
    v = direction(35.0, inside)
    mat = material(0.2, 0.8, 30.0, 1.0, 1.5)
    u = jax.random.uniform(jax.random.PRNGKey(3), (20000, 3))
    d, p, f = _sample_batch(v, mat, u, cfg)
    p2 = _pdf_batch(v, mat, d, cfg)
    ok = np.asarray(p) > 0
    assert ok.mean() > 0.5
    # pdf() rebuilds the half vector from l in float32: near the critical angle, where F(v.m)
    # is steep, that moves the reflection probability by up to a few 1e-4 (measured 3.4e-4).
    np.testing.assert_allclose(np.asarray(p)[ok], np.asarray(p2)[ok], rtol=1e-3)
    f2 = np.asarray(_eval_batch(v, mat, d))
    # f as well, within float32 rounding; refractions that leave the glass at grazing angles are
    # ill-conditioned (f at the same direction in float32 is off float64's by up to 7.5e-4 in
    # this batch), and how XLA fuses a graph decides its rounding: since the sampler's graph
    # grew (index-matched glass) it and evaluate() are 1e-3 apart at three samples of 20000.
    np.testing.assert_allclose(np.asarray(f)[ok], f2[ok], rtol=2e-3, atol=1e-7)
    assert np.mean(np.abs(np.asarray(f)[ok] - f2[ok]) > 1e-7 + 1e-4 * np.abs(f2[ok])) < 1e-3


@pytest.mark.parametrize("kind", ["phong", "beckmann", "ggx"])
@pytest.mark.parametrize("alpha", [2.0, 50.0, 1e4])
def test_ndf_normalised_and_sampling_matches(kind, alpha):
    """integral of D(m) cos(m) over the hemisphere = 1 (quadrature in cos theta, tolerance 1e-3
    from the quadrature's error on 20000 nodes); the sampled cos theta has the matching CDF
    (Kolmogorov-Smirnov at 1e-3 significance)."""
    from scipy import stats

    # Substitution x = 1 - cos in log space resolves very sharp lobes.
    x = jnp.logspace(-12, 0, 20000)
    c = 1.0 - x
    f = ndf.distribution(c, jnp.float32(alpha), kind) * c * 2.0 * math.pi  # per unit cos
    integral = float(jnp.trapezoid(f * x, jnp.log(x)))
    assert abs(integral - 1.0) < 2e-3, integral

    u = jax.random.uniform(jax.random.PRNGKey(1), (20000,))
    cs, sn = ndf.sample_cos_theta(u, jnp.float32(alpha), kind)
    np.testing.assert_allclose(np.asarray(cs**2 + sn**2), 1.0, atol=1e-5)
    xs = np.sort(np.asarray(1.0 - cs, np.float64))
    # CDF of 1 - cos theta from the same quadrature
    xg = np.asarray(x, np.float64)
    dens = np.asarray(f, np.float64)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(xg))])
    cdf /= cdf[-1]
    res = stats.kstest(xs, lambda q: np.interp(q, xg, cdf))
    assert res.pvalue > 1e-3, res


def _albedo(v, mat, n=400_000, divide_eta=True, cfg=CFG):
    """Monte Carlo albedo (red channel) and its standard error, from BSDF samples."""
    u = jax.random.uniform(jax.random.PRNGKey(7), (n, 3))
    d, p, f = _sample_batch(v, mat, u, cfg)
    d, p, f = np.asarray(d), np.asarray(p), np.asarray(f)
    w = np.where(p > 0, f[:, 0] * np.abs(d[:, 0]) / np.maximum(p, 1e-30), 0.0)
    if divide_eta:
        crossed = d[:, 0] * float(v[0]) < 0
        eta_v, eta_l = (float(mat.ior), 1.0) if float(v[0]) < 0 else (1.0, float(mat.ior))
        w = np.where(crossed, w * (eta_l / eta_v) ** 2, w)
    return w.mean(), w.std() / math.sqrt(n)


GLOSSY_CASES = [(k, a) for k in ("phong", "beckmann", "ggx") for a in (0.0, 1.0, 20.0, 1000.0)]


@pytest.mark.parametrize("theta", [0.0, 30.0, 60.0, 80.0, 89.0])
@pytest.mark.parametrize("kind,alpha", GLOSSY_CASES)
def test_glossy_albedo_at_most_one(theta, kind, alpha):
    """Opaque glossy lobe with Ks = 1 (F = 1): albedo <= 1 + 4 standard errors, every NDF,
    roughness and direction tried (Phong uses its own Smith G1, see glasspt.bsdf.phong_smith)."""
    mean, se = _albedo(direction(theta), material(0.0, 1.0, alpha, 0.0, 1.0), divide_eta=False,
                       cfg=BsdfConfig(kind))
    assert mean <= 1.0 + 4 * se, (mean, se)


@pytest.mark.parametrize("inside", [False, True])
@pytest.mark.parametrize("theta", [0.0, 30.0, 60.0, 85.0])
def test_dielectric_energy(inside, theta):
    """Kt = 1, Ks = 1: reflected + transmitted energy (eta^2 divided out) <= 1 from either side,
    and it tends to 1 as the surface gets smooth (the only loss is Smith shadowing)."""
    v = direction(theta, inside)
    rough, se_r = _albedo(v, material(0.0, 1.0, 10.0, 1.0, 1.5))
    smooth, se_s = _albedo(v, material(0.0, 1.0, 1e5, 1.0, 1.5))
    assert rough <= 1.0 + 4 * se_r
    assert smooth <= 1.0 + 4 * se_s
    limit_tol = 2e-3 if theta < 80 else 2e-2  # grazing: G1 still < 1 at this alpha
    assert smooth >= 1.0 - limit_tol - 4 * se_s, smooth
    assert smooth >= rough - 4 * (se_r + se_s)


def test_generalized_reciprocity():
    """f(V->L)/eta_V^2 == f(L->V)/eta_L^2 for random pairs, eta_X the index on X's side.

    Run in float64 so that the comparison is not limited by float32 rounding of grazing cosines
    (|cos| down to 1e-4 amplifies a 6e-8 rounding to ~1e-3); in float64 the two sides must agree
    to 1e-9 relative.
    """
    with jax.enable_x64(True):
        _reciprocity_pairs()


def _reciprocity_pairs():
    n = jnp.asarray(N_UP, jnp.float64)
    c = lambda x: jnp.full(3, x, jnp.float64)  # noqa: E731
    mat = SurfaceMaterial(c(0.0), c(1.0), jnp.float64(20.0), c(1.0), jnp.float64(1.5))
    k = jax.random.normal(jax.random.PRNGKey(2), (4000, 2, 3), jnp.float64)
    k = k / jnp.linalg.norm(k, axis=-1, keepdims=True)

    def side_eta(x):
        return jnp.where(x[0] > 0, 1.0, mat.ior)

    def pair(v, l):
        return bsdf.evaluate(v, l, n, n, mat, CFG)[0] / side_eta(v) ** 2, bsdf.evaluate(
            l, v, n, n, mat, CFG
        )[0] / side_eta(l) ** 2

    a, b = jax.vmap(pair)(k[:, 0], k[:, 1])
    a, b = np.asarray(a), np.asarray(b)
    crossing = np.asarray(k[:, 0, 0] * k[:, 1, 0] < 0)
    assert (a[crossing] > 0).sum() > 200  # enough transmission pairs took part
    assert a.dtype == np.float64
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("ior", [1.25, 1.5, 2.4])
@pytest.mark.parametrize("inside", [False, True])
def test_snell_in_smooth_limit(ior, inside):
    mat = material(0.0, 1.0, 1e6, 1.0, ior)
    thetas = np.linspace(1.0, 85.0, 30)
    eta_v, eta_l = (ior, 1.0) if inside else (1.0, ior)
    crit = math.degrees(math.asin(eta_l / eta_v)) if eta_v > eta_l else 90.0
    # u[0] near 1 picks the transmission lobe; u[1] = 1e-6 puts the microfacet within ~1.4e-6 rad
    # of the normal at this alpha, so Snell must hold to float32 rounding (tolerance 1e-4).
    u = jnp.array([0.999, 1e-6, 0.25], jnp.float32)
    for th in thetas:
        v = direction(float(th), inside)
        s = bsdf.sample(v, N_UP, N_UP, mat, u, CFG)
        l = np.asarray(s.direction)
        if th < crit - 0.5:
            assert l[0] * float(v[0]) < 0, f"theta {th}: expected refraction"
            sin_v = math.sin(math.radians(th))
            sin_l = math.hypot(l[1], l[2])
            assert abs(eta_v * sin_v - eta_l * sin_l) < 1e-4, (th, eta_v * sin_v, eta_l * sin_l)
            assert l[1] * float(v[1]) < 0  # refracted to the other side of the normal's plane
        elif th > crit + 0.5:
            assert l[0] * float(v[0]) > 0, f"theta {th}: expected total internal reflection"
            np.testing.assert_allclose(l, [float(v[0]), -float(v[1]), -float(v[2])], atol=1e-4)


def test_tir_exactly_beyond_critical_angle():
    ior = 1.5
    crit = math.asin(1.0 / ior)
    below = math.cos(crit + 1e-4)
    above = math.cos(crit - 1e-4)
    r_beyond = fresnel.cos_transmitted_sq(jnp.float32(below), jnp.float32(ior), jnp.float32(1.0))
    r_within = fresnel.cos_transmitted_sq(jnp.float32(above), jnp.float32(ior), jnp.float32(1.0))
    assert float(r_beyond) < 0 < float(r_within)
    for kind in ("schlick", "exact"):
        assert float(fresnel.dielectric(jnp.float32(below), ior, 1.0, kind)) == 1.0
        assert float(fresnel.dielectric(jnp.float32(above), ior, 1.0, kind)) < 1.0


@pytest.mark.parametrize("kind", ["schlick", "exact"])
def test_dielectric_fresnel_values(kind):
    ior = 1.5
    f0 = ((ior - 1) / (ior + 1)) ** 2
    assert abs(float(fresnel.dielectric(jnp.float32(1.0), 1.0, ior, kind)) - f0) < 1e-6
    assert abs(float(fresnel.dielectric(jnp.float32(1.0), ior, 1.0, kind)) - f0) < 1e-6
    assert float(fresnel.dielectric(jnp.float32(1e-4), 1.0, ior, kind)) > 0.99
    # Entering at theta_i and leaving along the reverse refracted path see the same F (Schlick is
    # evaluated at the outer angle; the exact formula is symmetric).
    ci = math.cos(math.radians(50.0))
    ct = math.sqrt(1 - (1 - ci * ci) / ior**2)
    a = float(fresnel.dielectric(jnp.float32(ci), 1.0, ior, kind))
    b = float(fresnel.dielectric(jnp.float32(ct), ior, 1.0, kind))
    assert abs(a - b) < 1e-5


def test_exact_fresnel_brewster_angle():
    ior = 1.5
    theta_b = math.atan(ior)
    f = float(fresnel.dielectric(jnp.float32(math.cos(theta_b)), 1.0, ior, "exact"))
    # At Brewster's angle rp = 0 so F = rs^2 / 2.
    ci = math.cos(theta_b)
    ct = math.sqrt(1 - (1 - ci * ci) / ior**2)
    rs = (ci - ior * ct) / (ci + ior * ct)
    assert abs(f - 0.5 * rs * rs) < 1e-5


@pytest.mark.parametrize("alpha", [1e4, 1e6, 1e8])
@pytest.mark.parametrize("inside", [False, True])
def test_smooth_limit_finite(alpha, inside):
    mat = material(0.0, 1.0, alpha, 1.0, 1.5)
    v = direction(40.0, inside)
    u = jax.random.uniform(jax.random.PRNGKey(5), (2000, 3))
    d, p, f = _sample_batch(v, mat, u)
    for x in (d, p, f, _pdf_batch(v, mat, d), _eval_batch(v, mat, d)):
        assert np.all(np.isfinite(np.asarray(x)))
    assert float(jnp.mean(p > 0)) > 0.99


def test_zero_scattering_material_gives_invalid_sample():
    mat = material(0.0, 0.0, 10.0, 0.0, 1.0)
    s = bsdf.sample(direction(20.0), N_UP, N_UP, mat, jnp.array([0.3, 0.4, 0.5]), CFG)
    assert float(s.pdf) == 0.0 and np.all(np.asarray(s.f) == 0.0)


def test_lobe_weights_sum_to_one_and_follow_fresnel():
    macro = BsdfConfig(dielectric_sampling="macro")
    mat = material(0.5, 1.0, 20.0, 1.0, 1.5)
    w_normal = np.asarray(bsdf.lobe_weights(direction(0.0), N_UP, N_UP, mat, macro))
    w_grazing = np.asarray(bsdf.lobe_weights(direction(85.0), N_UP, N_UP, mat, macro))
    np.testing.assert_allclose(w_normal.sum(), 1.0, rtol=1e-6)
    assert w_grazing[1] > w_normal[1]  # more reflection at grazing angles (Fresnel)
    w_tir = np.asarray(bsdf.lobe_weights(direction(60.0, True), N_UP, N_UP, mat, macro))
    # Inside beyond the critical angle the macro Fresnel is 1, but the transmission lobe keeps
    # its floor: rough microfacets still refract there.
    np.testing.assert_allclose(w_tir[2], bsdf.bsdf.TRANSMIT_FLOOR / (0.5 + 1.0 + bsdf.bsdf.TRANSMIT_FLOOR),
                               rtol=1e-6)
    # Microfacet first: one weight for both microfacet lobes, split at m by Fresnel there.
    micro = BsdfConfig(dielectric_sampling="microfacet")
    w_micro = np.asarray(bsdf.lobe_weights(direction(0.0), N_UP, N_UP, mat, micro))
    np.testing.assert_allclose(w_micro, [w_normal[0], w_normal[1] + w_normal[2], 0.0], rtol=1e-6)


@pytest.mark.parametrize("inside", [False, True])
def test_microfacet_first_reflects_with_fresnel_at_m(inside):
    """With Kd = 0 and Ks = 1 the probability of a reflection, given m, is F(v.m): the fraction
    of reflected samples equals the mean of F(v.m) over the sampled microfacets (4.5 binomial
    standard errors), beyond the critical angle from inside too."""
    mat = material(0.0, 1.0, 20.0, 1.0, 1.5)
    v = direction(50.0 if inside else 30.0, inside)
    cfg = BsdfConfig(dielectric_sampling="microfacet")
    n = 200_000
    u = jax.random.uniform(jax.random.PRNGKey(11), (n, 3))
    smp = jax.jit(jax.vmap(lambda uu: bsdf.sample(v, N_UP, N_UP, mat, uu, cfg)))(u)
    p_reflect = np.asarray(smp.weights[:, 1])
    reflected = np.asarray(smp.lobe) == bsdf.REFLECT
    mean_p = p_reflect.mean()
    assert 0.0 < mean_p < 1.0
    assert abs(reflected.mean() - mean_p) < 4.5 * math.sqrt(mean_p * (1 - mean_p) / n)
    # Each sample's weights are (0, F(v.m), 1 - F(v.m)) at its own microfacet.
    np.testing.assert_allclose(np.asarray(smp.weights).sum(axis=1), 1.0, rtol=1e-6)


def test_phong_smith_table_matches_its_integral():
    """The tabulated Phong G1 against the direct integral at points between the table's nodes:
    the bicubic spline errs by at most 2e-3 anywhere (measured over 8000 random points: worst
    near alpha = 0), so 3e-3 bounds it; at normal incidence G1 = 1; at ALPHA_MAX it meets
    Walter's approximation within 2e-3."""
    from glasspt.bsdf import phong_smith

    cos_v = np.array([0.013, 0.11, 0.37, 0.71, 0.97])
    for alpha in (0.0, 0.7, 13.0, 450.0, 7000.0):
        exact = cos_v / phong_smith.projected_area(cos_v, alpha)
        table = np.asarray(phong_smith.phong_g1(jnp.asarray(cos_v, jnp.float32), jnp.float32(alpha)))
        np.testing.assert_allclose(table, exact, atol=3e-3)
    assert float(phong_smith.phong_g1(jnp.float32(1.0), jnp.float32(5.0))) == pytest.approx(1.0, abs=1e-6)
    c = jnp.asarray(cos_v, jnp.float32)
    at_max = ndf.smith_g1(c, jnp.ones_like(c), jnp.float32(phong_smith.ALPHA_MAX), "phong")
    above = ndf.smith_g1(c, jnp.ones_like(c), jnp.float32(phong_smith.ALPHA_MAX * 1.0001), "phong")
    np.testing.assert_allclose(np.asarray(at_max), np.asarray(above), atol=2e-3)


def test_phong_smith_table_derivative_is_continuous_at_its_nodes():
    """Left and right derivatives of the tabulated G1 meet at a node, in cos_v and in alpha
    (a linear table's kinks there made finite differences disagree with autodiff). On either
    side, 1e-4 (in node units) away, the spline's slope differs from the node's by at most
    1e-4 * max|G1''|, a few percent of the slope jump a linear table has; 2e-3 relative bounds it."""
    with jax.enable_x64(True):
        from glasspt.bsdf import phong_smith

        alpha = jnp.float64(200.0)
        k = np.sqrt(0.5 * 200.0 + 1.0)
        for node in (20, 40, 60):
            z = node / (phong_smith._N_Z - 1)
            cos_node = z / np.sqrt(z * z + (k * (1.0 - z)) ** 2)
            slopes = [float(jax.grad(phong_smith.phong_g1)(jnp.float64(cos_node * (1 + s)), alpha))
                      for s in (-1e-6, 1e-6)]
            assert slopes[0] == pytest.approx(slopes[1], rel=2e-3)
        u_node = 30
        la = phong_smith._LOG_A0 + (phong_smith._LOG_A1 - phong_smith._LOG_A0) * u_node / (phong_smith._N_ALPHA - 1)
        a_node = np.exp(la) - 2.0
        slopes = [float(jax.grad(phong_smith.phong_g1, argnums=1)(jnp.float64(0.3), jnp.float64(a_node * (1 + s))))
                  for s in (-1e-6, 1e-6)]
        assert slopes[0] == pytest.approx(slopes[1], rel=2e-3)


@pytest.mark.parametrize("kind", ["ggx", "beckmann", "phong"])
def test_rough_glass_refracts_beyond_the_critical_angle(kind):
    """Inside rough glass (GGX a = 0.2, ior 1.5) at 57 degrees, beyond the 41.8 degree critical
    angle: the sampled albedo (f |cos| / pdf, eta^2 not divided out) equals the integral of
    f |cos| by quadrature of :func:`bsdf.evaluate`, and some of it is transmitted (GGX: about a
    fifth, as Mitsuba 3's roughdielectric gives, 0.205 of 0.992; Phong's lighter tails 2.6%). The
    sampler used to pick the transmission lobe with weight 1 - F(macro normal) = 0 there and lost that light (found by
    the Mitsuba reference suite). Tolerance: 4 Monte Carlo standard errors plus the
    quadrature's error, bounded by comparing 2048 x 1024 against 1024 x 512 nodes."""
    v = direction(57.3, inside=True)
    mat = material(0.0, 1.0, 2.0 / 0.2**2 - 2.0, 1.0, 1.5)
    cfg = BsdfConfig(kind, "exact")
    u = jax.random.uniform(jax.random.PRNGKey(3), (400_000, 3))
    d, p, f = (np.asarray(x) for x in _sample_batch(v, mat, u, cfg))
    w = np.where(p > 0, f[:, 0] * np.abs(d[:, 0]) / np.maximum(p, 1e-30), 0.0)
    mc, se = w.mean(), w.std() / math.sqrt(len(w))
    transmitted_mc = np.where(d[:, 0] > 0, w, 0.0).mean()  # inside: V.x < 0, so L.x > 0 crossed

    ev = jax.jit(jax.vmap(lambda l: bsdf.evaluate(v, l, N_UP, N_UP, mat, cfg)[0]))

    def quadrature(nz: int, nphi: int) -> tuple[float, float]:
        # Midpoint rule in (cos theta about N_UP, phi): d omega = dz dphi.
        z = (np.arange(nz) + 0.5) / nz * 2.0 - 1.0
        phi = (np.arange(nphi) + 0.5) / nphi * 2.0 * math.pi
        zz, pp = np.meshgrid(z, phi, indexing="ij")
        r = np.sqrt(1.0 - zz**2)
        dirs = np.stack([zz, r * np.cos(pp), r * np.sin(pp)], -1).reshape(-1, 3).astype(np.float32)
        vals = np.asarray(ev(jnp.asarray(dirs))).reshape(nz, nphi) * np.abs(zz)
        cell = (2.0 / nz) * (2.0 * math.pi / nphi)
        return float(vals.sum() * cell), float(vals[z > 0].sum() * cell)

    total, transmitted = quadrature(2048, 1024)
    coarse, _ = quadrature(1024, 512)
    tol = 4 * se + abs(total - coarse)
    assert abs(mc - total) <= tol, (mc, se, total, coarse)
    assert transmitted > 0.02 * total and abs(transmitted_mc - transmitted) <= tol, (transmitted_mc, transmitted)


def _ndf_reference(c: np.ndarray, alpha: float, kind: str) -> np.ndarray:
    """D(m) in float64 straight from its formula (0 at cos_m <= 0, the module's convention)."""
    up = c > 0
    c = np.where(up, c, 1.0)
    a2 = 2.0 / (alpha + 2.0)
    tan2 = (1.0 - c * c) / (c * c)
    if kind == "phong":
        d = (alpha + 2.0) / (2.0 * math.pi) * c**alpha
    elif kind == "beckmann":
        d = np.exp(-tan2 / a2) / (math.pi * a2 * c**4)
    else:
        d = a2 / (math.pi * c**4 * (a2 + tan2) ** 2)
    return np.where(up, d, 0.0)


@pytest.mark.parametrize("kind", ["phong", "beckmann", "ggx"])
@pytest.mark.parametrize("alpha", [0.0, 2.0, 50.0, 1e4, 1e8])
def test_ndf_finite_at_grazing_microfacets(kind, alpha):
    """D(m) and its derivatives (forward and reverse, in cos_m and alpha) are finite for
    microfacets down to cos_m = 1e-30, where cos^4 underflows float32, and D agrees with its
    float64 formula everywhere: rtol 5e-5 covers float32 rounding of exp's argument (up to
    ~150 before D underflows, times 2^-24 per rounding, a few roundings), and atol 1e-30 x the
    peak the values that float32 cannot hold."""
    cos = np.array([0.0, 1e-30, 1e-20, 1e-12, 1e-10, 3e-10, 1e-9, 1e-6, 1e-3, 0.05, 0.3, 0.7,
                    0.99, 0.999999, 1.0], np.float32)
    c, a = jnp.asarray(cos), jnp.float32(alpha)
    d = np.asarray(ndf.distribution(c, a, kind))
    ref = _ndf_reference(cos.astype(np.float64), float(a), kind)
    np.testing.assert_allclose(d, ref, rtol=5e-5, atol=1e-30 * ref.max())

    f = lambda cc, aa: ndf.distribution(cc, aa, kind)  # noqa: E731
    _, tangent = jax.jvp(f, (c, jnp.full_like(c, a)), (jnp.ones_like(c), jnp.ones_like(c)))
    g_cos, g_alpha = jax.vmap(jax.grad(f, argnums=(0, 1)), (0, None))(c, a)
    for x in (tangent, g_cos, g_alpha):
        assert np.all(np.isfinite(np.asarray(x))), (kind, alpha, np.asarray(x))


def test_a_model_chosen_per_material_is_that_model_exactly():
    """With a tuple of NDFs / Fresnel models, a material's index picks one: sample, pdf and
    evaluate equal those of the single-model config, for every model, to the bit (16 random
    directions each, the lobe drawn too)."""
    import jax
    import jax.numpy as jnp

    from glasspt.bsdf import bsdf

    rng = np.random.default_rng(3)
    ng = jnp.array([0.0, 0.0, 1.0])
    kinds = ("beckmann", "ggx", "phong")
    v = rng.normal(size=(16, 3))
    v = jnp.asarray(v / np.linalg.norm(v, axis=1, keepdims=True), jnp.float32)
    u = jnp.asarray(rng.uniform(size=(16, 3)), jnp.float32)

    def run(mat, cfg):
        smp = jax.vmap(lambda v_, u_: bsdf.sample(v_, ng, ng, mat, u_, cfg))(v, u)
        f, p = jax.vmap(lambda v_, l_: bsdf.eval_and_pdf(v_, l_, ng, ng, mat, cfg))(v, smp.direction)
        return [np.asarray(x) for x in (*smp, f, p)]

    for dielectric, fresnels in ((True, ("exact", "schlick")), (False, ("none", "schlick"))):
        kt = jnp.array([0.8, 0.6, 0.5]) if dielectric else jnp.zeros(3)
        ks = jnp.ones(3) if dielectric else jnp.array([0.7, 0.5, 0.3])
        mat1 = bsdf.SurfaceMaterial(jnp.zeros(3), ks, jnp.float32(60.0), kt, jnp.float32(1.45))
        for ni, nk in enumerate(kinds):
            for fi, fk in enumerate(fresnels):
                a = run(mat1, bsdf.BsdfConfig(nk, fk))
                b = run(mat1._replace(ndf=jnp.int32(ni), fresnel=jnp.int32(fi)), bsdf.BsdfConfig(kinds, fresnels))
                assert np.any(a[2] > 0)
                for x, y in zip(a, b, strict=True):
                    np.testing.assert_array_equal(x, y)
