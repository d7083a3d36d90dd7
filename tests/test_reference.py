"""glasspt against Mitsuba 3 (marker ``reference``): every reference scene agrees within noise on
every tile, and an 8% absorption error is detected.

Each comparison renders 16 independent 64x64 images of 16 spp in each renderer (Mitsuba's
``scalar_rgb``, which needs no LLVM) and tests 8x8-pixel tiles per channel with Welch's t, at a
family-wise false-alarm rate of 1% per scene (Bonferroni over the 192 tile-channels; see
:mod:`glasspt.reference.compare`). Seeds are fixed, so the outcome is deterministic. About
1 minute 40 s on 2 cores.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy import stats

from glasspt.reference.compare import compare_replicates
from glasspt.reference.suite import ALL_CASES, CASES, MODEL_CASES, phong_exponent, render_glasspt

pytest.importorskip("mitsuba", reason="the reference suite needs Mitsuba 3: pip install -e '.[reference]'")
from glasspt.reference.mitsuba_render import render_mitsuba

pytestmark = pytest.mark.reference

SIZE, SPP, REPLICATES, TILE, FAMILY_ALPHA = 64, 16, 16, 8, 0.01


@functools.cache
def _mitsuba(name: str) -> np.ndarray:
    case = ALL_CASES[name]
    return render_mitsuba(case.scene(), SPP, REPLICATES, width=SIZE, height=SIZE, aligned=case.aligned,
                          smooth_dielectric=case.smooth_dielectric, first_seed=1000).images


def _glasspt(scene) -> np.ndarray:
    return render_glasspt(scene, SPP, REPLICATES, width=SIZE, height=SIZE).images


@pytest.mark.parametrize("name", list(CASES))
def test_reference_scene_agrees_with_mitsuba(name):
    c = compare_replicates(_glasspt(CASES[name].scene()), _mitsuba(name), TILE, FAMILY_ALPHA)
    assert c.agrees, (c.summary(), c.failing.tolist())
    # The whole-image means, per channel, at 1% over the 3 channels (normal approximation: the
    # image mean is an average over 4096 pixels and 16 replicates).
    assert np.all(np.abs(c.image_z) < stats.norm.isf(0.01 / 6)), c.image_z


def test_absorption_error_is_detected():
    """Power on a real scene: glasspt with the tinted sphere's green Kt at 0.30 instead of 0.35
    (about 8% less green through a 0.6-unit chord) must disagree with Mitsuba at 0.35."""
    scene = CASES["glass_tinted"].scene()
    scene.materials.Kt[scene.materials.index("glass"), 1] = 0.30
    c = compare_replicates(_glasspt(scene), _mitsuba("glass_tinted"), TILE, FAMILY_ALPHA)
    assert not c.agrees and set(c.failing[:, 2].tolist()) == {1}, c.failing.tolist()


def test_tile_statistics_calibrated_and_powerful():
    """compare_replicates on synthetic replicates: identical distributions pass (fixed seed); a
    3% bias in one tile, 6 of that tile's standard errors, is found in that tile only."""
    rng = np.random.default_rng(0)
    base = rng.uniform(0.2, 1.0, (1, 32, 32, 3))
    a = base + 0.1 * rng.standard_normal((16, 32, 32, 3))
    b = base + 0.1 * rng.standard_normal((20, 32, 32, 3))
    null = compare_replicates(a, b, tile=8)
    assert null.agrees and abs(null.rel_mse / null.rel_mse_noise - 1.0) < 0.1
    biased = b.copy()
    # se of a tile mean: 0.1 / sqrt(64 * K) per renderer, combined ~ 0.0042; 0.025 is ~6 se.
    biased[:, 8:16, 16:24, 1] += 0.025
    hit = compare_replicates(a, biased, tile=8)
    assert hit.failing.tolist() == [[1, 2, 1]]


def test_translation_of_models():
    """The Mitsuba dict says what glasspt means: GGX width, -log Kt, depth + 1, vertical fov."""
    from glasspt.reference.mitsuba_render import use_variant
    from glasspt.reference.mitsuba_scene import ReferenceError_, mitsuba_scene_dict

    use_variant("scalar_rgb")
    scene = CASES["glass_tinted"].scene()
    d = mitsuba_scene_dict(scene)
    assert d["integrator"]["max_depth"] == scene.settings.max_depth + 1
    assert d["sensor"]["fov_axis"] == "y" and d["sensor"]["fov"] == scene.camera.fov
    glass = next(v for k, v in d.items() if k.startswith("sphere_") and v["bsdf"]["type"] == "roughdielectric")
    assert glass["bsdf"]["alpha"] == pytest.approx(0.08) and glass["bsdf"]["ext_ior"] == 1.0
    medium = glass["interior"]
    sigma = np.array(medium["sigma_t"]["value"]) * medium["scale"]
    np.testing.assert_allclose(np.exp(-sigma), [0.85, 0.35, 0.15], rtol=1e-6)
    assert phong_exponent(0.08) == pytest.approx(2 / 0.08**2 - 2)

    with pytest.raises(ReferenceError_, match=r"render\.ndf"):
        mitsuba_scene_dict(MODEL_CASES["glass_rough_phong_exact"].scene())
    room = CASES["room"].scene()
    room.materials.Kd[room.materials.index("floor")] = 0.3  # Lambert + Schlick(F0 = 1): no equivalent
    room.materials.Ks[room.materials.index("floor")] = 0.5
    with pytest.raises(ReferenceError_, match=r"materials\.floor: Lambert plus a Schlick lobe"):
        mitsuba_scene_dict(room)


def test_translation_of_the_environment():
    """A constant sky becomes a ``constant`` emitter of its radiance times the scale; an
    environment map, whose orientation is not matched to Mitsuba's ``envmap``, is refused."""
    from pathlib import Path

    from glasspt.reference.mitsuba_render import use_variant
    from glasspt.reference.mitsuba_scene import ReferenceError_, mitsuba_scene_dict
    from glasspt.scene.loader import parse_scene

    use_variant("scalar_rgb")
    data = {"film": {"width": 8, "height": 8}, "camera": {"eye": [0, 0, 3], "target": [0, 0, 0], "fov": 40},
            "environment": {"radiance": [0.5, 1.0, 2.0], "scale": 3.0},
            "materials": {"glass": {"Ks": 1.0, "alpha": 100.0, "Kt": 1.0, "ior": 1.5, "ndf": "ggx",
                                    "fresnel": "exact"}},
            "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "glass"}]}
    scene = parse_scene(data, Path("sky.toml"))
    env = mitsuba_scene_dict(scene)["environment"]
    assert env["type"] == "constant"
    np.testing.assert_allclose(env["radiance"]["value"], [1.5, 3.0, 6.0], rtol=1e-6)
    scene.environment.texture[0, 0] = 0.0  # a texture that is not constant: a map
    with pytest.raises(ReferenceError_, match=r"sky\.toml: environment\.file"):
        mitsuba_scene_dict(scene)
