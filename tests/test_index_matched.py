"""Index-matched glass (|ior - 1| < INDEX_MATCHED, ior = 1 included): finite values and finite
forward-mode tangents where the soak found NaN and Inf (issue 19), the pass-through it should be,
and the same estimator as the general formulas on either side of the threshold."""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from glasspt import bsdf
from glasspt.bsdf.bsdf import TRANSMIT, BsdfConfig, SurfaceMaterial
from glasspt.bsdf.eta import INDEX_MATCHED, index_matched
from glasspt.mathutil import dot, safe_div

FIELDS = ("Kd", "Ks", "alpha", "Kt", "ior")

# The vertex of the soak's jvp-random:sky_glass render 0 (seed 933463382) whose tangent went
# non-finite first: pixel 261, sample 4, the camera ray meeting clear_glass (ior 0.99996,
# alpha 5.45e7) from outside; u picks the transmission lobe.
SOAK_V = np.array([0.20346061885356903, -0.051709435880184174, 0.9777166247367859])
SOAK_N = np.array([-0.11139300465583801, 0.8078752160072327, 0.5787307024002075])
SOAK_U = np.array([0.7858504056930542, 0.3174222707748413, 0.24231421947479248])
SOAK_MAT = dict(Kd=[0.0, 0.874542236328125, 0.0], Ks=[0.0, 0.0, 0.0], alpha=54523792.0,
                Kt=[0.5052181482315063, 0.7636677622795105, 0.043114177882671356], ior=0.9999643564224243)

CONFIGS = [BsdfConfig(), BsdfConfig("ggx", "exact", "microfacet"), BsdfConfig("beckmann", "exact")]
CONFIG_IDS = ["phong-schlick-macro", "ggx-exact-microfacet", "beckmann-exact-macro"]


def _material(Kd, Ks, alpha, Kt, ior) -> SurfaceMaterial:
    c = lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (3,))  # noqa: E731
    return SurfaceMaterial(c(Kd), c(Ks), jnp.float32(alpha), c(Kt), jnp.float32(ior))


def _ones(mat: SurfaceMaterial) -> tuple:
    return tuple(jnp.ones_like(x) for x in tuple(mat)[:5])


def _sample_jvp(v, n, u, mat, tangent, cfg):
    """The sample's direction, f, pdf and path weight f |l.n| / pdf (formed as the integrator
    forms it), with their forward-mode tangents along ``tangent`` (5 fields)."""
    def fn(fields):
        s = bsdf.sample(v, n, n, SurfaceMaterial(*fields), u, cfg)
        weight = s.f * safe_div(jnp.abs(dot(s.direction, n)), s.pdf, eps=1e-30)
        return (s.direction, s.f, s.pdf, weight), s
    out, tan, s = jax.jvp(fn, (tuple(mat)[:5],), (tangent,), has_aux=True)
    return out, tan, s


def _eval_jvp(v, wo, n, mat, tangent, cfg):
    def fn(fields):
        return bsdf.eval_and_pdf(v, wo, n, n, SurfaceMaterial(*fields), cfg)
    return jax.jvp(fn, (tuple(mat)[:5],), (tangent,))


def _finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree_util.tree_leaves(tree))


def test_threshold():
    assert INDEX_MATCHED == 1e-3
    iors = jnp.asarray([1.0, 1.0 + 1e-6, 1.0 - 4e-5, 1.0 + 0.999e-3, 1.0011, 0.9989, 0.99, 1.5], jnp.float32)
    assert np.asarray(index_matched(iors)).tolist() == [True, True, True, True, False, False, False, False]


@pytest.mark.parametrize("field", FIELDS)
def test_soak_vertex_is_finite_in_every_field(field, monkeypatch):
    """The soak's failing vertex, jitted and eager: a valid refraction with finite values and
    tangents, whose weight and tangent are those of the general formulas in float64. Before the
    fix the half vector came out 12 lobe widths off, and the result hung on rounding: lost
    (eager), weight 1.257 with d/d ior -106 (this jit), an infinite tangent (the renderer's)."""
    tangent = tuple(jnp.ones_like(x) if name == field else jnp.zeros_like(x)
                    for name, x in zip(FIELDS, tuple(_material(**SOAK_MAT))[:5], strict=True))
    v, n, u = (jnp.asarray(x, jnp.float32) for x in (SOAK_V, SOAK_N, SOAK_U))
    mat = _material(**SOAK_MAT)
    results, deltas = [], []
    for fn in (partial(_sample_jvp, cfg=BsdfConfig()), jax.jit(partial(_sample_jvp, cfg=BsdfConfig()))):
        (wo, f, p, w), tan, s = fn(v, n, u, mat, tangent)
        assert int(s.lobe) == TRANSMIT
        assert _finite((wo, f, p, w)) and _finite(tan), (field, tan)
        assert float(p) > 0.0, "the refraction is lost"
        deltas.append(bool(getattr(s, "delta", False)))
        # No interface to speak of: the ray goes on within 1e-4 rad.
        assert float(dot(wo, -v)) > 1.0 - 1e-8
        results.append((np.asarray(w), np.asarray(tan[3])))
        # eval and pdf see no delta lobe: zero and finite at the sampled direction and near it.
        for d in (wo, -v, -v + 1e-4 * n):
            d = d / jnp.linalg.norm(d)
            (fe, pe), (tfe, tpe) = _eval_jvp(v, d, n, mat, tangent, BsdfConfig())
            assert _finite((fe, pe, tfe, tpe))
            assert np.all(np.asarray(fe) == 0.0) and float(pe) == 0.0
    # The reference: the general formulas (no threshold) in float64, where the half vector of
    # ior 0.99996 is still resolved (rounding 1e-16 against a vector 7e-5 long), from v and n
    # normalised in float64 (their float32 norms, 1 +- 6e-8, alone turn it by 7e-4 rad).
    monkeypatch.setattr("glasspt.bsdf.eta.INDEX_MATCHED", 0.0)
    with jax.enable_x64(True):
        cast = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
        unit = lambda x: cast(x) / jnp.linalg.norm(cast(x))  # noqa: E731
        mat64 = SurfaceMaterial(*(cast(x) for x in tuple(mat)[:5]))
        (_, _, p64, w64), tan64, s64 = _sample_jvp(unit(SOAK_V), unit(SOAK_N), cast(SOAK_U), mat64,
                                                   tuple(cast(x) for x in tangent), BsdfConfig())
        assert float(p64) > 1e10 and not bool(s64.delta)
        w64, tw64 = np.asarray(w64), np.asarray(tan64[3])
    for w, tw in results:
        np.testing.assert_allclose(w, w64, rtol=1e-5)
        np.testing.assert_allclose(tw, tw64, rtol=1e-4, atol=1e-9)
    assert all(deltas), "a delta sample"


IORS = [1.0, 1.0 + 1e-6, 1.0 - 1e-6, 1.0 + 4e-5, 1.0 - 4e-5, 0.99]
ALPHAS = [0.0, 1.0, 100.0, 1e4, 1e6, 5.45e7, 1e8]


@pytest.mark.parametrize("cfg", CONFIGS, ids=CONFIG_IDS)
def test_finite_values_and_tangents_near_ior_1(cfg):
    """Random directions on both sides and random uniforms (mostly the transmission lobe), at
    ior in {1, 1 +- 1e-6, 1 +- 4e-5, 0.99} and alpha from 0 to 1e8: the sample's direction, f,
    pdf and weight, and eval / pdf at the sampled direction and at random ones, are finite with
    finite forward-mode tangents in all material fields at once. Before the fix up to 3% of the
    refractions had a non-finite weight tangent, and at ior 1 seven in ten were lost."""
    rng = np.random.default_rng(19)
    k = 256
    v = rng.normal(size=(k, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    l_rand = rng.normal(size=(k, 3))
    l_rand /= np.linalg.norm(l_rand, axis=1, keepdims=True)
    u = rng.uniform(size=(k, 3))
    u[:, 0] = 0.3 + 0.7 * u[:, 0]
    v, l_rand, u = (jnp.asarray(x, jnp.float32) for x in (v, l_rand, u))
    n = jnp.asarray([0.0, 0.0, 1.0], jnp.float32)

    @jax.jit
    def check(mat):
        t = _ones(mat)

        def one(v_, u_, lr):
            out, tan, s = _sample_jvp(v_, n, u_, mat, t, cfg)
            ev = _eval_jvp(v_, out[0], n, mat, t, cfg)
            er = _eval_jvp(v_, lr, n, mat, t, cfg)
            leaves = jax.tree_util.tree_leaves((out, tan, ev, er))
            ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
            refracted = (s.lobe == TRANSMIT) & ((s.structure // 3) % 2 == 1)
            return ok, refracted, refracted & (s.pdf > 0.0)
        return jax.vmap(one)(v, u, l_rand)

    for ior in IORS:
        for alpha in ALPHAS:
            mat = _material(0.2, 0.5, alpha, [0.9, 0.5, 0.0], ior)
            ok, refracted, kept = (np.asarray(x) for x in check(mat))
            assert ok.all(), (ior, alpha, int((~ok).sum()))
            # Refractions are lost only where a rough surface's steep microfacets send them
            # back to V's side (as at any ior; GGX's long tail loses ~1% at alpha 1e4);
            # near-smooth glass keeps them.
            if alpha >= 1e6:
                assert kept.sum() >= 0.99 * refracted.sum(), (ior, alpha, kept.sum(), refracted.sum())


@pytest.mark.parametrize("inside", [False, True])
def test_ior_1_is_a_straight_pass_through(inside):
    """ior = 1 (exact Fresnel, Ks = 0, near-smooth): no interface at all. Every refraction goes
    straight on, and its weight |v.m| G / (|n.v| (m.n)) is 1 on average (the glass is
    invisible); before the fix most refractions were lost."""
    mat = _material(0.0, 0.0, 1e6, 1.0, 1.0)
    cfg = BsdfConfig("phong", "exact")
    rng = np.random.default_rng(3)
    k = 2048
    n = jnp.asarray([0.0, 0.0, 1.0], jnp.float32)
    cos = rng.uniform(0.05, 1.0, k)
    phi = rng.uniform(0.0, 2 * math.pi, k)
    s_ = np.sqrt(1 - cos**2)
    v = np.stack([s_ * np.cos(phi), s_ * np.sin(phi), cos], axis=1) * (-1.0 if inside else 1.0)
    u = rng.uniform(size=(k, 3))
    v, u = jnp.asarray(v, jnp.float32), jnp.asarray(u, jnp.float32)
    s = jax.jit(jax.vmap(lambda v_, u_: bsdf.sample(v_, n, n, mat, u_, cfg)))(v, u)
    assert np.all(np.asarray(s.lobe) == TRANSMIT) and np.all(np.asarray(s.delta))
    assert np.all(np.asarray(s.pdf) > 0.0)
    np.testing.assert_allclose(np.asarray(s.direction), -np.asarray(v), atol=2e-6)
    weight = np.asarray(s.f)[:, 0] * np.abs(np.asarray(s.direction)[:, 2]) / np.asarray(s.pdf)
    # Per sample |v.m| / (|n.v| (m.n)) = 1 + O(tan(theta_v) theta_m): within 5% at cos_v 0.05.
    np.testing.assert_allclose(weight, 1.0, atol=0.05)
    assert abs(weight.mean() - 1.0) < 2e-3, weight.mean()


@pytest.mark.parametrize("ior", [1.0 + 0.5 * INDEX_MATCHED, 1.0 - 0.5 * INDEX_MATCHED])
def test_delta_weight_is_the_general_formulas_ratio(ior, monkeypatch):
    """At one ior inside the threshold, where the general formulas are still well conditioned
    (alpha 1e4), the delta sample (weight formed at m) and the general BTDF / pdf (the
    threshold set to 0) give the same directions and weights to 1e-3 with the same uniforms:
    the convention changes which formulas run, not the estimate."""
    cfg = BsdfConfig()
    rng = np.random.default_rng(7)
    k = 512
    n = jnp.asarray([0.0, 0.0, 1.0], jnp.float32)
    v = rng.normal(size=(k, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.2
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    u = rng.uniform(size=(k, 3))
    u[:, 0] = 0.999  # the transmission lobe
    v, u = jnp.asarray(v, jnp.float32), jnp.asarray(u, jnp.float32)
    mat = _material(0.0, 1.0, 1e4, 1.0, ior)

    def weights():
        def one(v_, u_):
            s = bsdf.sample(v_, n, n, mat, u_, cfg)
            return s.direction, s.f * jnp.abs(s.direction[2]) / jnp.where(s.pdf > 0, s.pdf, 1.0), s.delta, s.pdf
        return [np.asarray(x) for x in jax.jit(jax.vmap(one))(v, u)]

    delta = weights()
    monkeypatch.setattr("glasspt.bsdf.eta.INDEX_MATCHED", 0.0)
    general = weights()
    assert np.all(delta[2]) and not np.any(general[2])
    assert np.all(delta[3] > 0) and np.all(general[3] > 0)
    np.testing.assert_array_equal(delta[0], general[0])
    np.testing.assert_allclose(delta[1], general[1], rtol=1e-3)


def test_reverse_mode_finite_at_the_soak_vertex():
    """Reverse mode (image_vjp's) through the same vertex, and through ior = 1 exactly."""
    v, n, u = (jnp.asarray(x, jnp.float32) for x in (SOAK_V, SOAK_N, SOAK_U))
    for ior in (SOAK_MAT["ior"], 1.0, 1.0 + 1e-6):
        mat = _material(**{**SOAK_MAT, "ior": ior})

        def weight(fields):
            s = bsdf.sample(v, n, n, SurfaceMaterial(*fields), u, BsdfConfig())
            return jnp.sum(s.f * safe_div(jnp.abs(dot(s.direction, n)), s.pdf, eps=1e-30))

        g = jax.jit(jax.grad(weight))(tuple(mat)[:5])
        assert _finite(g), (ior, g)


@pytest.mark.parametrize("cfg", CONFIGS[:2], ids=CONFIG_IDS[:2])
def test_reverse_mode_finite_near_ior_1(cfg):
    """jax.grad of the sum of sample weights and of eval / pdf at the sampled directions, over
    random directions (grazing ones included) at ior 1, 1 + 1e-6 and 0.99996, alpha 1 to 1e8."""
    rng = np.random.default_rng(23)
    k = 512
    v = rng.normal(size=(k, 3))
    v[: k // 4, 2] *= 1e-3  # grazing
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    u = rng.uniform(size=(k, 3))
    u[:, 0] = 0.3 + 0.7 * u[:, 0]
    v, u = jnp.asarray(v, jnp.float32), jnp.asarray(u, jnp.float32)
    n = jnp.asarray([0.0, 0.0, 1.0], jnp.float32)

    @jax.jit
    def grads(fields):
        def total(fields):
            mat = SurfaceMaterial(*fields)

            def one(v_, u_):
                s = bsdf.sample(v_, n, n, mat, u_, cfg)
                w = s.f * safe_div(jnp.abs(dot(s.direction, n)), s.pdf, eps=1e-30)
                f, p = bsdf.eval_and_pdf(v_, jax.lax.stop_gradient(s.direction), n, n, mat, cfg)
                return jnp.sum(w) + 1e-3 * (jnp.sum(f) + p)
            return jnp.sum(jax.vmap(one)(v, u))
        return jax.grad(total)(fields)

    for ior in (1.0, 1.0 + 1e-6, 0.9999643564224243):
        for alpha in (1.0, 1e4, 5.45e7, 1e8):
            g = grads(tuple(_material(0.2, 0.5, alpha, [0.9, 0.5, 0.0], ior))[:5])
            assert _finite(g), (ior, alpha, g)


def test_furnace_index_matched_glass_vanishes():
    """A whole render: non-absorbing near-smooth glass of ior 1 and 0.99996 (alpha 5.45e7, exact
    Fresnel) in a uniform emitter of radiance 1 renders as the emitter (within 4.5 standard
    errors plus 1e-3 for Smith G), and the forward-mode render in every material field is
    finite. Before the fix ior 1 rendered dark (lost refractions)."""
    from glasspt.integrator.render import Renderer
    from glasspt.scene import parse_scene

    for ior in (1.0, SOAK_MAT["ior"]):
        scene = parse_scene({
            "film": {"width": 12, "height": 12},
            "camera": {"eye": [0.0, 0.0, 2.5], "target": [0.0, 0.0, 0.0], "up": [0, 1, 0], "fov": 40.0},
            "render": {"spp": 16, "max_depth": 12, "seed": 0, "fresnel": "exact"},
            "materials": {"glass": {"Ks": 1.0, "Kt": 1.0, "ior": ior, "alpha": 5.45e7},
                          "furnace": {"emission": 1.0}},
            "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "glass"},
                       {"type": "sphere", "center": [0, 0, 0], "radius": 8.0, "material": "furnace"}],
        })
        r = Renderer(scene)
        img, _ = r.render(64, seed=2)
        px = img.reshape(-1, 3).astype(np.float64)
        mean, se = px.mean(0), px.std(0, ddof=1) / math.sqrt(len(px))
        assert np.all(np.abs(mean - 1.0) < 4.5 * se + 1e-3), (ior, mean, se)
        ids = jnp.arange(r.npix, dtype=jnp.int32)
        ones = jax.tree_util.tree_map(jnp.ones_like, r.materials)
        val, tan = jax.jvp(lambda m, r=r, ids=ids: r.render_pixels_refill_jax(m, ids, jnp.int32(8), jnp.uint32(4)),
                           (r.materials,), (ones,))
        assert _finite((val, tan)), ior
