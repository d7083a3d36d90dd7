"""Derivatives: BSDF values against finite differences, and render derivatives in Kt and Ks
against central differences under common random numbers (``glasspt gradcheck``)."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from glasspt import bsdf
from glasspt.bsdf.bsdf import BsdfConfig, SurfaceMaterial
from glasspt.errors import UsageError
from glasspt.gradcheck import run_gradcheck
from glasspt.params import get_vector, parse_params, set_vector
from glasspt.scene import parse_scene

N = np.array([1.0, 0.0, 0.0])


def _dir(theta, inside=False, phi=0.0):
    t, p = math.radians(theta), math.radians(phi)
    v = np.array([math.cos(t), math.sin(t) * math.cos(p), math.sin(t) * math.sin(p)])
    return -v if inside else v


# (V angle, V inside, L angle, L phi, L on the far side): away from TIR and grazing angles
PAIRS = [(30.0, False, 25.0, 180.0, True), (20.0, True, 35.0, 180.0, True),
         (40.0, False, 35.0, 170.0, False), (10.0, True, 15.0, 200.0, False)]


@pytest.mark.parametrize("pair", PAIRS)
@pytest.mark.parametrize("cfg", [BsdfConfig("phong"), BsdfConfig("ggx", "exact")], ids=["phong", "ggx-exact"])
def test_bsdf_eval_and_pdf_derivatives_match_finite_differences(pair, cfg):
    """check_grads in float64, forward and reverse mode, in Kd, Ks, alpha, Kt and ior. Central
    differences with step 1e-4 in float64 err by ~1e-8 relative, far inside check_grads' 1e-3."""
    th_v, inside, th_l, phi_l, far = pair
    with jax.enable_x64(True):
        n = jnp.asarray(N, jnp.float64)
        v = jnp.asarray(_dir(th_v, inside), jnp.float64)
        l = jnp.asarray(_dir(th_l, inside != far, phi_l), jnp.float64)
        args = (jnp.full(3, 0.3, jnp.float64), jnp.full(3, 0.8, jnp.float64), jnp.float64(30.0),
                jnp.array([0.9, 0.5, 0.2], jnp.float64), jnp.float64(1.45))
        # The lobe-selection weights are stop-gradient by design (a discrete choice carries no
        # derivative), so the pdf is differentiated with them held at the base point (select=).
        base = SurfaceMaterial(*args)

        def fn(kd, ks, alpha, kt, ior):
            mat = SurfaceMaterial(kd, ks, alpha, kt, ior)
            f, p = bsdf.eval_and_pdf(v, l, n, n, mat, cfg, select=base)
            return jnp.concatenate([f, p[None]])

        assert np.all(np.isfinite(np.asarray(fn(*args))))
        check_grads(fn, args, order=1, modes=("fwd", "rev"), eps=1e-4, atol=1e-6, rtol=1e-3)



# (V angle, V inside, lobe-picking uniform, direction uniforms): one sample per lobe and side,
# away from TIR, grazing angles and lobe boundaries (the weights at the base point are about
# (0.232, 0.022, 0.746) outside, so u0 = 0.1, 0.243 and 0.8 pick diffuse, reflection, transmission).
SAMPLES = [(25.0, False, 0.1, (0.3, 0.6)), (25.0, False, 0.243, (0.4, 0.2)),
           (25.0, False, 0.8, (0.35, 0.7)), (15.0, True, 0.8, (0.3, 0.4))]


@pytest.mark.parametrize("case", SAMPLES)
def test_bsdf_sample_derivatives_match_finite_differences(case):
    """The sampled direction, its BSDF value and pdf as functions of Kd, Ks, alpha, Kt and ior at
    fixed uniforms (lobe weights held at the base point): check_grads in float64, both modes,
    as for eval and pdf. The sampled direction moves with alpha (microfacet normal) and with
    ior (refraction); both derivatives are checked here."""
    th_v, inside, u0, (u1, u2) = case
    with jax.enable_x64(True):
        n = jnp.asarray(N, jnp.float64)
        v = jnp.asarray(_dir(th_v, inside), jnp.float64)
        u = jnp.asarray([u0, u1, u2], jnp.float64)
        args = (jnp.full(3, 0.3, jnp.float64), jnp.full(3, 0.8, jnp.float64), jnp.float64(30.0),
                jnp.array([0.9, 0.5, 0.2], jnp.float64), jnp.float64(1.45))
        base = SurfaceMaterial(*args)

        def fn(kd, ks, alpha, kt, ior):
            s = bsdf.sample(v, n, n, SurfaceMaterial(kd, ks, alpha, kt, ior), u, BsdfConfig(), base)
            return jnp.concatenate([s.direction, s.f, s.pdf[None]])

        out = np.asarray(fn(*args))
        assert np.all(np.isfinite(out)) and out[-1] > 0.0  # a valid sample
        check_grads(fn, args, order=1, modes=("fwd", "rev"), eps=1e-4, atol=1e-6, rtol=1e-3)


@pytest.mark.parametrize("alpha", [1e4, 1e7])
@pytest.mark.parametrize("ior", [1.0 + 1e-6, 1.5])
def test_no_nan_in_derivatives_at_hard_cases(alpha, ior):
    """Grazing, TIR, Kt channel 0, huge alpha, ior close to 1: derivatives stay finite."""
    mat = SurfaceMaterial(jnp.zeros(3), jnp.ones(3), jnp.float32(alpha), jnp.array([1.0, 0.0, 0.5]),
                          jnp.float32(ior))
    for v, u in [(_dir(89.9), (0.9, 0.3, 0.2)), (_dir(60.0, True), (0.9, 0.3, 0.2)), (_dir(0.0), (0.2, 0.5, 0.5))]:
        v = jnp.asarray(v, jnp.float32)
        n = jnp.asarray(N, jnp.float32)

        def weight(m, v=v, n=n, u=u):
            s = bsdf.sample(v, n, n, SurfaceMaterial(*m), jnp.asarray(u, jnp.float32), BsdfConfig())
            return jnp.sum(s.f) * jnp.abs(s.direction[0]) / jnp.maximum(s.pdf, 1e-30)

        g = jax.grad(weight)(tuple(mat)[:5])  # the parameters, not the model ids
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(g))


def _glass_room(kt=(0.8, 0.5, 0.3)):
    q = lambda c, e1, e2, m: {"type": "quad", "corner": c, "edge1": e1, "edge2": e2, "material": m}  # noqa: E731
    return parse_scene({
        "film": {"width": 32, "height": 32},
        "camera": {"eye": [0, 1, 3.4], "target": [0, 0.8, 0], "fov": 40},
        "render": {"spp": 4, "max_depth": 6},
        "materials": {"white": {"Kd": 0.7}, "red": {"Kd": [0.7, 0.1, 0.1]}, "light": {"emission": 8.0},
                      "glass": {"Ks": 1.0, "Kt": list(kt), "ior": 1.4, "alpha": 200.0}},
        "shapes": [q([-1, 0, -1], [0, 0, 2], [2, 0, 0], "white"), q([-1, 0, -1], [2, 0, 0], [0, 2, 0], "white"),
                   q([-1, 0, -1], [0, 2, 0], [0, 0, 2], "red"),
                   {"type": "sphere", "center": [0, 1.7, 0], "radius": 0.25, "material": "light"},
                   {"type": "sphere", "center": [0, 0.6, 0], "radius": 0.45, "material": "glass"}],
    })


def test_render_derivative_in_kt_ks_kd_emission_matches_central_differences():
    """One glass sphere in the room, 32x32: the image loss's derivative in each channel of Kt,
    Ks, a wall's Kd and the light's emission agrees with central differences within the
    float32-and-step tolerance documented in glasspt.gradcheck, and every pixel value agrees (with
    lobe and light choices held at the base point, the estimator is smooth in these parameters at
    fixed random numbers)."""
    rep = run_gradcheck(_glass_room(), ["glass.Kt", "glass.Ks", "white.Kd", "light.emission"], spp=4, seed=0,
                        min_pixel_fraction=1.0)
    for e in rep.entries:
        assert e.loss_ok, (e.name, e.loss_ad, e.loss_fd, e.loss_tol)
        assert e.pixel_fraction == 1.0, (e.name, e.pixel_fraction, e.worst)
        assert abs(e.loss_ad - e.loss_fd) <= 1e-3 * abs(e.loss_fd) + 1e-7  # and much closer than the bound
    assert rep.passed


def test_render_derivative_in_ior_and_kt_matches_central_differences_off_structure_changes():
    """One glass sphere in the room, 32x32, 4 spp: ior and each channel of Kt. Pixels where a
    sample path changes its discrete structure within the steps (another surface hit, a TIR
    outcome, a light sample that starts or stops counting, another tangent frame) carry jumps
    that the derivative of the estimator lacks by design; they are detected by path signatures,
    counted, and left out. On every other pixel value, and on the loss over those pixels,
    autodiff agrees with the central difference within the float32 rounding and truncation
    tolerance of glasspt.gradcheck. Moving ior moves refracted rays, so some pixels do change
    (but few); Kt moves nothing, so none do."""
    rep = run_gradcheck(_glass_room(), ["glass.ior", "glass.Kt"], spp=4, seed=0, min_pixel_fraction=1.0)
    ior, kt = rep.entries[0], rep.entries[1:]
    assert 0 < ior.changed_pixels < 0.1 * ior.total_pixels, ior.changed_pixels
    assert all(e.changed_pixels == 0 for e in kt)
    for e in rep.entries:
        assert e.loss_ok, (e.name, e.loss_ad, e.loss_fd, e.loss_tol)
        assert e.pixel_fraction == 1.0, (e.name, e.pixels - e.pixels_agree, e.worst)
    assert rep.passed


def test_parameter_names_and_vectors():
    scene = _glass_room()
    params = parse_params(["glass.ior", "glass.Kt"], scene.materials)
    from glasspt.integrator.device_scene import device_materials

    mats = device_materials(scene.materials)
    theta = get_vector(mats, params)
    np.testing.assert_allclose(np.asarray(theta), [1.4, 0.8, 0.5, 0.3], rtol=1e-6)
    new = set_vector(mats, params, jnp.array([1.5, 0.1, 0.2, 0.3]))
    assert float(new.ior[params[0].index]) == pytest.approx(1.5)
    for bad, words in [("glass", "MATERIAL.FIELD"), ("nope.ior", "unknown material"),
                       ("glass.roughness", "unknown field")]:
        with pytest.raises(UsageError, match=words):
            parse_params([bad], scene.materials)


def test_reverse_mode_by_batches_matches_forward_mode():
    """Renderer.image_vjp (reverse mode, one batch at a time, checkpointed bounces) gives the
    same loss gradient as forward mode, entry by entry, to float32 rounding (rtol 1e-4)."""
    from glasspt.integrator.render import Renderer

    scene = _glass_room()
    r = Renderer(scene, width=16, height=16, batch_paths=256 * 2)  # 2 passes a batch: 2 batches
    params = parse_params(["glass.ior", "glass.Kt", "white.Kd"], scene.materials)
    base = r.materials
    theta0 = get_vector(base, params)
    spp, seed = 4, 3

    def loss_of_theta(theta):
        img = r.render_jax(set_vector(base, params, theta), spp, seed, select=base)
        return 0.5 * jnp.mean(img**2)

    fwd = np.asarray(jax.jacfwd(loss_of_theta)(theta0))
    img = r.render_jax(base, spp, seed, select=base)
    cot = img / img.size  # d(0.5 mean(img^2)) / d img
    g = r.image_vjp(base, cot, spp, seed, select=base)
    rev = np.asarray(get_vector(g, params))
    np.testing.assert_allclose(rev, fwd, rtol=1e-4, atol=1e-9)


@pytest.mark.slow
def test_reverse_mode_is_finite_on_a_path_that_hits_the_light():
    """Scene1 at 128x128, pixel 4244, sample 10, seed 0: a path that ends on the sphere light.
    Its reverse-mode derivative in the light material's alpha and ior was NaN (0 * NaN through
    lobes that a light does not have); a material that scatters nothing now holds them."""
    from glasspt.integrator.render import Renderer
    from glasspt.scene import load_scene

    scene = load_scene(Path(__file__).resolve().parent.parent / "scenes" / "scene1.toml")
    r = Renderer(scene, width=128, height=128)
    base = r.materials
    fn = r.pass_fn(1, roi=1)
    ids = jnp.asarray([4244], jnp.int32)

    def pixel(m):
        return fn(r.frame, m, r.geometry, r.light_spheres, jnp.uint32(0), jnp.int32(10),
                  jax.lax.stop_gradient(base), None, ids)

    out, pull = jax.vjp(pixel, base)
    g = pull(jnp.ones_like(out))[0]
    assert float(jnp.sum(out)) > 0.0  # the path does carry light
    for name, v in g._asdict().items():
        assert np.all(np.isfinite(np.asarray(v))), name
