"""Whole-renderer tests: furnaces, radiance compression into glass, Beer's law, MIS agreement,
determinism, and the bundled scenes rendering without NaN.

Tolerances come from the estimator's own spread: a pixel of an S-spp render is a mean of S
independent path samples, so the image mean over P pixels has standard error std(pixels)/sqrt(P)
(pixels are independent estimates of the same value in a furnace). "Within noise" means within
4.5 standard errors (two-sided p < 7e-6 per comparison), plus, where stated, a bound on a known
deterministic bias (Smith shadowing of a near-smooth microfacet lobe).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from glasspt.integrator.render import Renderer
from glasspt.scene import load_scene, parse_scene

SCENES = Path(__file__).resolve().parent.parent / "scenes"
Z = 4.5


def furnace_scene(inner: dict, camera_eye=(0.0, 0.0, 2.5), fov=40.0, size=16, max_depth=8, mis="power"):
    return parse_scene({
        "film": {"width": size, "height": size},
        "camera": {"eye": list(camera_eye),
                   "target": [0.0, 0.0, 0.0] if camera_eye != (0.0, 0.0, 0.0) else [0.0, 0.0, -1.0],
                   "up": [0, 1, 0], "fov": fov},
        "render": {"spp": 16, "max_depth": max_depth, "seed": 0, "mis": mis},
        "materials": {"inner": inner, "furnace": {"emission": 1.0}},
        "shapes": [
            {"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "inner"},
            {"type": "sphere", "center": [0, 0, 0], "radius": 8.0, "material": "furnace"},
        ],
    })


def mean_and_se(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    px = img.reshape(-1, 3).astype(np.float64)
    return px.mean(0), px.std(0, ddof=1) / math.sqrt(len(px))


@pytest.mark.parametrize("mis", ["power", "nee", "bsdf"])
def test_white_furnace_diffuse(mis):
    """A Kd = 1 sphere inside a uniform emitter of radiance 1 renders as 1 (it reflects all)."""
    img, _ = Renderer(furnace_scene({"Kd": 1.0}, mis=mis)).render(64, seed=1)
    mean, se = mean_and_se(img)
    assert np.all(np.abs(mean - 1.0) < Z * se + 1e-5), (mean, se)
    assert np.all(np.isfinite(img))


def test_furnace_smooth_glass_vanishes():
    """Non-absorbing near-smooth glass (Kt = 1, alpha = 1e5) inside a uniform emitter renders as
    the emitter. Known bias: Smith G of the alpha = 1e5 lobe loses < 1e-3 (only rays within
    ~0.4 deg of grazing see G1 < 1), added to the tolerance."""
    scene = furnace_scene({"Ks": 1.0, "Kt": 1.0, "ior": 1.5, "alpha": 1e5}, max_depth=24)
    img, _ = Renderer(scene).render(128, seed=2)
    mean, se = mean_and_se(img)
    assert np.all(np.abs(mean - 1.0) < Z * se + 1e-3), (mean, se)


@pytest.mark.parametrize("ior", [1.25, 1.5])
def test_radiance_compresses_into_denser_medium(ior):
    """Camera at the centre of a smooth glass sphere (index n) looking out along the normal at a
    uniform emitter L = 1: with one scattering event it sees n^2 (1 - F0) L (radiance-mode BTDF).

    max_depth = 1 keeps only the direct transmission (the F0 reflection would come back through
    the centre and need a second event). Tolerance: 4.5 standard errors of the pixel values
    (the only randomness is the reflect/transmit choice and the lobe's width) plus 1e-3 for
    the alpha = 1e5 lobe's spread about the normal."""
    scene = furnace_scene({"Ks": 1.0, "Kt": 1.0, "ior": ior, "alpha": 1e5}, camera_eye=(0.0, 0.0, 0.0),
                          fov=20.0, max_depth=1)
    img, _ = Renderer(scene).render(256, seed=3)
    f0 = ((ior - 1) / (ior + 1)) ** 2
    expected = ior**2 * (1 - f0)
    mean, se = mean_and_se(img)
    assert np.all(np.abs(mean - expected) < Z * se + 1e-3 * expected), (mean, se, expected)


def test_beer_attenuation_along_a_diameter():
    """A ray along the diameter of a smooth absorbing glass sphere (radius 1, index 1.5) in a
    uniform emitter: with two scattering events the pixel is F0 (reflected at entry, then the
    emitter) + (1 - F0)^2 exp(2 log Kt) (refracted in and out along the chord of length 2; the
    n^2 of entering cancels the 1/n^2 of leaving). A 1x1 film with a 0.01 deg field of view
    keeps the ray on the diameter; tolerance as in the compression test."""
    kt = np.array([0.9, 0.5, 0.1])
    scene = parse_scene({
        "film": {"width": 1, "height": 1},
        "camera": {"eye": [0, 0, 4.0], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 0.01},
        "render": {"spp": 16, "max_depth": 2, "seed": 0},
        "materials": {"glass": {"Ks": 1.0, "Kt": kt.tolist(), "ior": 1.5, "alpha": 1e5},
                      "furnace": {"emission": 1.0}},
        "shapes": [
            {"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "glass"},
            {"type": "sphere", "center": [0, 0, 0], "radius": 8.0, "material": "furnace"},
        ],
    })
    r = Renderer(scene)
    spp = 8192
    img, _ = r.render(spp, seed=4)
    f0 = 0.04
    expected = f0 + (1 - f0) ** 2 * np.exp(2.0 * np.log(kt))
    # Each path's value lies in [0, 1] (the reflected branch gives 1, the refracted one Kt^2 or,
    # reflected inside, 0), so its standard deviation is at most 1/2.
    se = 0.5 / math.sqrt(spp)
    np.testing.assert_array_less(np.abs(img[0, 0] - expected), Z * se + 1e-3)


def test_kt_zero_channel_absorbs_without_nan():
    kt = [1.0, 0.0, 0.5]
    scene = furnace_scene({"Ks": 1.0, "Kt": kt, "ior": 1.5, "alpha": 1e4}, max_depth=8)
    img, _ = Renderer(scene).render(16, seed=0)
    assert np.all(np.isfinite(img))


def test_kt_zero_channel_absorbs_fully_in_thin_glass():
    """A smooth glass sphere of radius 0.01 with Kt = (1, 0, 1) in a uniform emitter, seen along a
    diameter (chord 0.02): every path that enters the glass loses its green, so green is the
    surface reflection alone, F0 = 0.04 at normal incidence (Schlick at cos = 1; the 8x8 film
    spans +-0.005 deg, so 1 - cos < 1e-4 and the (1 - cos)^5 term is nil). Red and blue, which
    nothing absorbs, stay near 1.

    Tolerance: the 64 pixels are independent estimates of the same value, so the film's mean has
    standard error std(pixels) / 8; 4.5 of them, plus 1e-3 for the alpha = 1e5 lobe's spread
    (as in the compression test). A floored log would transmit exp(-69 x 0.02) = 0.25 of the
    green: about 0.27 in all."""
    scene = parse_scene({
        "film": {"width": 8, "height": 8},
        "camera": {"eye": [0, 0, 1.0], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 0.01},
        "render": {"spp": 16, "max_depth": 8, "seed": 0},
        "materials": {"glass": {"Ks": 1.0, "Kt": [1.0, 0.0, 1.0], "ior": 1.5, "alpha": 1e5},
                      "furnace": {"emission": 1.0}},
        "shapes": [
            {"type": "sphere", "center": [0, 0, 0], "radius": 0.01, "material": "glass"},
            {"type": "sphere", "center": [0, 0, 0], "radius": 8.0, "material": "furnace"},
        ],
    })
    img, _ = Renderer(scene).render(256, seed=6)
    mean, se = mean_and_se(img)
    f0 = 0.04
    assert abs(mean[1] - f0) < Z * se[1] + 1e-3, (mean, se)
    assert np.all(mean[[0, 2]] > 0.95), mean


def test_beer_transmittance_of_zero_and_tiny_channels():
    """exp(t log Kt) per channel: exactly 0 for a 0 channel at any length t > 0, Kt^t otherwise
    (float64 reference), with finite derivatives in Kt and t for every Kt in (0, 1]."""
    import jax
    import jax.numpy as jnp

    from glasspt.integrator.path import beer_transmittance

    kt = np.array([0.0, 1e-37, 1e-30, 1e-10, 0.5, 1.0], np.float32)
    for t in (1e-3, 0.02, 1.0, 100.0):
        tr = np.asarray(beer_transmittance(jnp.float32(t), jnp.asarray(kt)))
        np.testing.assert_allclose(tr, kt.astype(np.float64) ** t, rtol=1e-5, atol=1e-38)
        assert tr[0] == 0.0
        g_kt, g_t = jax.vmap(jax.grad(beer_transmittance, argnums=(0, 1)), (None, 0))(
            jnp.float32(t), jnp.asarray(kt[1:]))
        assert np.all(np.isfinite(np.asarray(g_kt))) and np.all(np.isfinite(np.asarray(g_t))), (t, g_kt, g_t)
        _, tangent = jax.jvp(lambda k, t=t: beer_transmittance(jnp.float32(t), k), (jnp.asarray(kt),),
                             (jnp.ones(len(kt), jnp.float32),))
        assert np.all(np.isfinite(np.asarray(tangent))), (t, tangent)


def _mis_scene(mis: str):
    """A small room with diffuse walls, a glossy sphere and a rough glass sphere: every MIS
    strategy converges here with modest variance."""
    return parse_scene({
        "film": {"width": 24, "height": 24},
        "camera": {"eye": [0, 1, 3.4], "target": [0, 1, 0], "up": [0, 1, 0], "fov": 40},
        "render": {"spp": 16, "max_depth": 4, "seed": 0, "mis": mis},
        "materials": {
            "white": {"Kd": 0.7}, "red": {"Kd": [0.7, 0.1, 0.1]}, "glossy": {"Kd": 0.2, "Ks": 0.5, "alpha": 30},
            "glass": {"Ks": 1.0, "Kt": 0.9, "ior": 1.4, "alpha": 40}, "light": {"emission": 6.0},
        },
        "shapes": [
            {"type": "quad", "corner": [-1, 0, -1], "edge1": [0, 0, 2], "edge2": [2, 0, 0], "material": "white"},
            {"type": "quad", "corner": [-1, 0, -1], "edge1": [2, 0, 0], "edge2": [0, 2, 0], "material": "white"},
            {"type": "quad", "corner": [-1, 0, -1], "edge1": [0, 2, 0], "edge2": [0, 0, 2], "material": "red"},
            {"type": "quad", "corner": [-1, 2, -1], "edge1": [2, 0, 0], "edge2": [0, 0, 2], "material": "white"},
            {"type": "sphere", "center": [0, 1.6, 0], "radius": 0.3, "material": "light"},
            {"type": "sphere", "center": [-0.4, 0.35, 0], "radius": 0.35, "material": "glossy"},
            {"type": "sphere", "center": [0.45, 0.3, 0.2], "radius": 0.3, "material": "glass"},
        ],
    })


def test_mis_strategies_converge_to_the_same_image():
    """Power, balance, NEE-only and BSDF-only estimate the same integral. Each is rendered as R
    independent replicates (different seeds); 6x6-pixel tile means are compared pairwise with
    the power heuristic by a z-score whose variance comes from the replicates' spread."""
    from scipy import stats

    reps, spp = 8, 8
    tiles = {}
    for mis in ("power", "balance", "nee", "bsdf"):
        r = Renderer(_mis_scene(mis))
        imgs = np.stack([r.render(spp, seed=100 + k)[0] for k in range(reps)])
        t = imgs.reshape(reps, 4, 6, 4, 6, 3).mean(axis=(2, 4))  # (reps, 4, 4, 3)
        tiles[mis] = (t.mean(0), t.std(0, ddof=1) / math.sqrt(reps))
        assert np.all(np.isfinite(imgs))
    m0, s0 = tiles["power"]
    n_tests = 3 * 4 * 4 * 3
    # The variances come from 8 replicates each, so z follows (about) Student's t with
    # 2 (reps - 1) = 14 dof; the bound is its two-sided 1e-4 quantile over all comparisons.
    bound = stats.t.ppf(1.0 - 1e-4 / (2 * n_tests), df=2 * (reps - 1))
    for mis in ("balance", "nee", "bsdf"):
        m, s = tiles[mis]
        z = np.abs(m - m0) / np.sqrt(s * s + s0 * s0 + 1e-12)
        assert z.max() < bound, (mis, float(z.max()), bound)


def test_determinism():
    r = Renderer(_mis_scene("power"))
    a, _ = r.render(4, seed=7)
    b, _ = Renderer(_mis_scene("power")).render(4, seed=7)
    c, _ = r.render(4, seed=8)
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()


def test_lane_refill_matches_the_fixed_loop():
    """Lane refill traces the same paths as the fixed-length loop (same counters), so the images
    agree up to float rounding (accumulation order): a few ulps, far below any noise."""
    scene = _mis_scene("power")
    fixed, _ = Renderer(scene, lanes=0).render(4, seed=5)
    refill, _ = Renderer(scene, lanes=256).render(4, seed=5)  # far fewer lanes than paths
    np.testing.assert_allclose(refill, fixed, rtol=1e-4, atol=1e-6)


def test_pixel_refill_matches_the_fixed_loop_with_its_forward_derivative():
    """Lane refill over a list of pixels (the fit's renders) traces the same paths as the fixed
    loop's pixel render: values and forward-mode tangents (d/d Kd of the back wall) agree up to
    float rounding, with the path count traced (one compile for two spp) and fewer lanes than
    paths; a lobe-choice table passes through."""
    import jax
    import jax.numpy as jnp

    scene = _mis_scene("power")
    r = Renderer(scene, lanes=64)
    ids = jnp.asarray([3, 40, 41, 77, 100, 143], jnp.int32)
    sel = jax.lax.stop_gradient(r.materials)

    def with_kd(x, fn):
        return fn(r.materials._replace(Kd=r.materials.Kd.at[0].set(x)))

    x0, t0 = r.materials.Kd[0], jnp.ones(3)
    for spp in (4, 8):
        fixed = jax.jvp(lambda x, spp=spp: with_kd(x, lambda m: r.render_pixels_jax(m, ids, spp, seed=5, select=sel)),
                        (x0,), (t0,))
        traced = jax.jit(lambda x, n: jax.jvp(
            lambda y: with_kd(y, lambda m: r.render_pixels_refill_jax(m, ids, n, seed=5, select=sel)), (x,), (t0,)))
        refill = traced(x0, jnp.int32(spp))
        for a, b in zip(refill, fixed, strict=True):
            assert float(jnp.max(jnp.abs(b))) > 0
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


def test_batch_size_does_not_change_the_image():
    scene = _mis_scene("power")
    a, _ = Renderer(scene, batch_paths=576).render(6, seed=3)  # one pass per batch
    b, _ = Renderer(scene).render(6, seed=3)  # all six passes in one batch
    c, _ = Renderer(scene, batch_paths=576, lanes=0).render(6, seed=3)
    d, _ = Renderer(scene, lanes=0).render(6, seed=3)
    np.testing.assert_allclose(c, d, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["room", "bunny_room", "scene1", "scene2", "scene3"])
def test_bundled_scenes_render_finite_at_64x64(name):
    scene = load_scene(SCENES / f"{name}.toml")
    img, _ = Renderer(scene, width=64, height=64).render(2, seed=0)
    assert img.shape == (64, 64, 3)
    assert np.all(np.isfinite(img))
    assert img.mean() > 0.01


def test_mis_weights_of_huge_and_zero_pdfs():
    """The MIS weights stay in [0, 1] and sum to 1 over the two strategies for float32 pdfs
    whose squares overflow (a tiny or distant light), for zeros and for infinities, and their
    derivatives stay finite there."""
    import jax
    import jax.numpy as jnp

    from glasspt.integrator.path import mis_weight

    big, tiny = 1e30, 1e-30
    cases = [  # (p_this, p_other, power weight)
        (1e20, 1e20, 0.5), (3e19, 1e19, 0.9), (big, 1.0, 1.0), (1.0, big, 0.0), (tiny, tiny, 0.5),
        (0.0, 1.0, 0.0), (1.0, 0.0, 1.0), (0.0, 0.0, 0.0), (np.inf, 1.0, 1.0), (1.0, np.inf, 0.0),
        (np.inf, np.inf, 0.5), (3.0, 4.0, 9.0 / 25.0),
    ]
    p_this = jnp.array([c[0] for c in cases], jnp.float32)
    p_other = jnp.array([c[1] for c in cases], jnp.float32)
    w = np.asarray(mis_weight(p_this, p_other, "power"))
    np.testing.assert_allclose(w, [c[2] for c in cases], rtol=1e-6, atol=1e-7)
    both = (np.asarray(p_this) > 0) & (np.asarray(p_other) > 0)
    w_rev = np.asarray(mis_weight(p_other, p_this, "power"))
    np.testing.assert_allclose((w + w_rev)[both], 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(mis_weight(p_this, p_other, "balance"))[[0, 1, 11]],
                               [0.5, 0.75, 3.0 / 7.0], rtol=1e-6)

    finite = np.isfinite(np.asarray(p_this)) & np.isfinite(np.asarray(p_other))
    for mode in ("power", "balance"):
        grad = jax.vmap(jax.grad(lambda a, b, mode=mode: mis_weight(a, b, mode), argnums=(0, 1)))
        ga, gb = (np.asarray(g) for g in grad(p_this[finite], p_other[finite]))
        assert np.all(np.isfinite(ga)) and np.all(np.isfinite(gb)), (mode, ga, gb)
    # d w / d p_this at (3, 4): w = a^2 / (a^2 + b^2) -> 2 a b^2 / (a^2 + b^2)^2 = 96 / 625.
    g34 = jax.grad(lambda a: mis_weight(a, jnp.float32(4.0), "power"))(jnp.float32(3.0))
    np.testing.assert_allclose(float(g34), 96.0 / 625.0, rtol=1e-5)


def test_russian_roulette_keeps_the_expected_value():
    """Roulette from the first vertex, with the survival probability that sees eta^2 (default),
    the plain throughput one and the material albedo one (the fit's), against no roulette: same
    expected image. Rough absorbing
    glass (ior 1.5) in a furnace, so that most paths spend several vertices inside glass, where
    the two survival rules differ most. R = 8 independent replicates per rule; 6x6-pixel tile
    means compared by a z whose variance comes from the replicates' spread (Student's t with
    2 (R - 1) dof), at a two-sided 1e-4 over all tiles, channels and rules."""
    from dataclasses import replace

    from scipy import stats

    reps, spp, size = 8, 16, 24
    glass = {"Kd": 0.0, "Ks": 1.0, "alpha": 40.0, "Kt": [0.8, 0.6, 0.4], "ior": 1.5}
    scene = furnace_scene(glass, size=size, max_depth=10)
    scene = replace(scene, settings=replace(scene.settings, fresnel="exact"))
    tiles = {}
    rules = (("none", 11, "eta"), ("eta", 0, "eta"), ("throughput", 0, "throughput"), ("albedo", 0, "albedo"))
    for name, rr_depth, roulette in rules:
        r = Renderer(scene, rr_depth=rr_depth)
        r.cfg = r.cfg._replace(roulette=roulette)
        imgs = np.stack([r.render(spp, seed=200 + k)[0] for k in range(reps)])
        assert np.all(np.isfinite(imgs))
        t = imgs.reshape(reps, 4, 6, 4, 6, 3).mean(axis=(2, 4))
        tiles[name] = (t.mean(0), t.std(0, ddof=1) / math.sqrt(reps))
    m0, s0 = tiles["none"]
    bound = stats.t.ppf(1.0 - 1e-4 / (2 * 3 * 4 * 4 * 3), df=2 * (reps - 1))
    for name in ("eta", "throughput", "albedo"):
        m, s = tiles[name]
        z = np.abs(m - m0) / np.sqrt(s * s + s0 * s0 + 1e-12)
        assert z.max() < bound, (name, float(z.max()), bound)


def test_microfacet_first_sampling_keeps_the_expected_value():
    """Microfacet-first dielectric sampling against the default lobe choice at the macro normal:
    same expected image, light sampling and MIS included (their pdfs weigh the lobes at the
    light direction's own half vector). Rough glass (alpha 40, ior 1.5) in a furnace whose
    inner sphere is lit by a small bright light, so that reflections of the light on the glass
    come from both strategies. Replicates and bound as in the roulette test above."""
    from scipy import stats

    reps, spp = 8, 16
    scene = parse_scene({
        "film": {"width": 24, "height": 24},
        "camera": {"eye": [0.0, 0.0, 2.5], "target": [0.0, 0.0, 0.0], "up": [0, 1, 0], "fov": 40.0},
        "render": {"spp": spp, "max_depth": 8, "seed": 0, "fresnel": "exact"},
        "materials": {"glass": {"Kd": 0.0, "Ks": 1.0, "alpha": 40.0, "Kt": [0.8, 0.6, 0.4], "ior": 1.5},
                      "sky": {"emission": 0.5}, "lamp": {"emission": 40.0}},
        "shapes": [
            {"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "glass"},
            {"type": "sphere", "center": [1.2, 1.5, 1.5], "radius": 0.25, "material": "lamp"},
            {"type": "sphere", "center": [0, 0, 0], "radius": 8.0, "material": "sky"},
        ],
    })
    tiles = {}
    for mode in ("macro", "microfacet"):
        r = Renderer(scene)
        r.cfg = r.cfg._replace(dielectric_sampling=mode)
        imgs = np.stack([r.render(spp, seed=300 + k)[0] for k in range(reps)])
        assert np.all(np.isfinite(imgs))
        t = imgs.reshape(reps, 4, 6, 4, 6, 3).mean(axis=(2, 4))
        tiles[mode] = (t.mean(0), t.std(0, ddof=1) / math.sqrt(reps))
    (m0, s0), (m1, s1) = tiles["macro"], tiles["microfacet"]
    bound = stats.t.ppf(1.0 - 1e-4 / (2 * 4 * 4 * 3), df=2 * (reps - 1))
    z = np.abs(m1 - m0) / np.sqrt(s1 * s1 + s0 * s0 + 1e-12)
    assert z.max() < bound, (float(z.max()), bound)
