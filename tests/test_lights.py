"""Environment map and emissive-triangle lights: samplers against their pdfs, light selection by
power, a white furnace under a constant sky, MIS agreement on the sky and many-lights scenes,
derivatives in the radiance scales, and the scene file's errors for bad skies and lights.

Tolerances: chi-square tests at significance 1e-3 (see chi2util); furnace pixels are
independent estimates of the same value, compared within 4.5 standard errors of their mean
(as in test_render); MIS agreement by tile z-scores whose variance comes from independent
replicates (as in test_render's MIS test).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from chi2util import bin_directions, chi2_test, expected_counts, sphere_grid
from scipy import stats

from glasspt.core.hit import NONE, SPHERE, TRIANGLE
from glasspt.errors import SceneError
from glasspt.geometry import embree_available, make_backend
from glasspt.integrator.device_scene import device_geometry, emissive_triangles
from glasspt.integrator.intersect import SHADOW_EPS, closest_hit, reaches_first
from glasspt.integrator.render import Renderer
from glasspt.io import write_exr
from glasspt.lights.environment import build_environment, env_lookup, sample_environment, texel_solid_angles
from glasspt.lights.table import light_table
from glasspt.params import parse_params, set_vector
from glasspt.scene import load_scene, parse_scene, rotation_matrix

SCENES = Path(__file__).resolve().parent.parent / "scenes"
SIGNIFICANCE = 1e-3
Z = 4.5


def _test_texture(h: int = 16) -> np.ndarray:
    """A map with smooth variation, a bright 2x2 'sun', and one black row (pdf 0 there)."""
    rng = np.random.default_rng(3)
    tex = rng.uniform(0.2, 1.0, (h, 2 * h, 3)).astype(np.float32)
    tex[3:5, 9:11] = 40.0
    tex[h - 2] = 0.0
    return tex


ROT = np.array([30.0, -50.0, 10.0])


@pytest.fixture(scope="module")
def env():
    return build_environment(_test_texture(), rotation_matrix(ROT), material=0, scene_radius=1.0)


def _draw(env, n: int, seed: int = 0):
    u = jax.random.uniform(jax.random.PRNGKey(seed), (n, 4))
    scale = jnp.ones(3, jnp.float32)
    dirs = jax.jit(jax.vmap(lambda uu: sample_environment(env, uu)))(u)
    _, pdf, texel = jax.jit(jax.vmap(lambda d: env_lookup(env, scale, d)))(dirs)
    return np.asarray(u), np.asarray(dirs), np.asarray(pdf), np.asarray(texel)


def test_environment_sampler_matches_its_pdf(env):
    """Pearson chi-square of 400k sampled directions against the pdf integrated over each bin
    (piecewise constant, so the bins cut by texel edges are resolved by sub = 20 points)."""
    n, nz, nphi, sub = 400_000, 32, 64, 20
    _, dirs, pdf, _ = _draw(env, n)
    obs = bin_directions(dirs, pdf > 0, nz, nphi)
    grid, domega = sphere_grid(nz, nphi, sub)
    scale = jnp.ones(3, jnp.float32)
    pg = jax.jit(jax.vmap(lambda d: env_lookup(env, scale, d)[1]))(jnp.asarray(grid.reshape(-1, 3)))
    exp, integral = expected_counts(np.asarray(pg).reshape(grid.shape[:-1]), domega, n)
    stat, dof, pval = chi2_test(obs, exp)
    assert pval > SIGNIFICANCE, (stat, dof, pval)
    assert abs(integral - 1.0) < 5e-3, integral  # midpoint rule over the grid


def test_environment_pdf_integrates_to_one(env):
    """Exactly (texel by texel), and the pdf is proportional to luminance, 0 on the black row."""
    h, w = env.texture.shape[:2]
    omega = texel_solid_angles(h, w)
    assert abs(omega.sum() - 4 * math.pi) < 1e-9
    pdf = np.asarray(env.texel_pdf, np.float64)
    assert abs((pdf * omega).sum() - 1.0) < 1e-5
    tex = np.asarray(env.texture, np.float64)
    lum = tex @ np.array([0.2126, 0.7152, 0.0722])
    np.testing.assert_allclose(pdf, lum / (lum * omega).sum(), rtol=1e-5)
    assert np.all(pdf[h - 2] == 0)


def test_environment_sample_lies_in_its_texel(env):
    """The texel the 2D CDF chose (recomputed here from the uniforms) is the texel the
    direction is looked up in, and the sampled direction never lands on a black texel."""
    u, dirs, pdf, texel = _draw(env, 50_000, seed=1)
    row_cdf, col_cdf = np.asarray(env.row_cdf), np.asarray(env.col_cdf)
    h, w = col_cdf.shape
    row = np.minimum(np.searchsorted(row_cdf, u[:, 0], side="right"), h - 1)
    col = np.array([min(np.searchsorted(col_cdf[r], x, side="right"), w - 1)
                    for r, x in zip(row, u[:, 1], strict=True)])
    same = texel == row * w + col
    assert same.mean() > 0.9995, same.mean()  # a mismatch needs a sample within float eps of an edge
    assert np.all(pdf > 0)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-5)


def test_environment_direction_convention():
    """Row 0 is the zenith (+y of the map), the centre column looks along -z, and rotate turns
    the map: a bright texel at the centre column of the middle rows is seen along R (0, 0, -1)."""
    tex = np.full((8, 16, 3), 1e-3, np.float32)
    tex[3:5, 7:9] = 100.0  # around theta = 90 deg, phi = 0
    for rot in ([0.0, 0.0, 0.0], [0.0, 90.0, 0.0]):
        e = build_environment(tex, rotation_matrix(np.array(rot)), material=0, scene_radius=1.0)
        _, dirs, _, _ = _draw(e, 2000, seed=2)
        mean = dirs.mean(0) / np.linalg.norm(dirs.mean(0))
        expect = rotation_matrix(np.array(rot)) @ np.array([0.0, 0.0, -1.0])
        assert np.dot(mean, expect) > 0.99, (rot, mean)


def _sky_scene(radiance, scale=1.0, mis="power", size=12):
    return parse_scene({
        "film": {"width": size, "height": size},
        "camera": {"eye": [0.0, 0.0, 2.5], "target": [0.0, 0.0, 0.0], "fov": 40.0},
        "render": {"max_depth": 8, "mis": mis},
        "environment": {"radiance": radiance, "scale": scale},
        "materials": {"white": {"Kd": 1.0}},
        "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "white"}],
    })


@pytest.mark.parametrize("mis", ["power", "nee", "bsdf"])
def test_white_furnace_under_a_constant_sky(mis):
    """A Kd = 1 sphere under a constant sky of radiance (0.5, 1, 2) x scale (2, 1, 0.5) renders
    as (1, 1, 1) everywhere, sphere and background alike."""
    img, _ = Renderer(_sky_scene([0.5, 1.0, 2.0], [2.0, 1.0, 0.5], mis)).render(32, seed=1)
    px = img.reshape(-1, 3).astype(np.float64)
    mean, se = px.mean(0), px.std(0, ddof=1) / math.sqrt(len(px))
    assert np.all(np.abs(mean - 1.0) < Z * se + 1e-5), (mean, se)
    assert np.all(np.isfinite(img))


def test_sky_irradiance_on_a_plane_matches_the_map():
    """One bounce off a huge Kd = 0.5 floor under the bundled sky: radiance Kd / pi times the
    map's irradiance, which for texels of constant radiance is exact in closed form,
    E = sum over upper-hemisphere texels of L (2 pi / W) (cos^2 theta_top - cos^2 theta_bottom) / 2.
    Pixels are independent estimates of it; within 4.5 standard errors."""
    from glasspt.io import read_exr_rgb

    tex = read_exr_rgb(SCENES / "sky.exr").astype(np.float64)
    h, w = tex.shape[:2]
    c = np.clip(np.cos(np.pi * np.arange(h + 1) / h), 0.0, None)
    band = (2 * np.pi / w) * 0.5 * (c[:-1] ** 2 - c[1:] ** 2)
    expect = 0.5 / np.pi * (tex * band[:, None, None]).sum(axis=(0, 1))
    scene = parse_scene({
        "film": {"width": 8, "height": 8},
        "camera": {"eye": [0, 1.0, 0], "target": [0, 0, 0], "up": [0, 0, -1], "fov": 10},
        "render": {"max_depth": 1},
        "environment": {"file": "sky.exr"},
        "materials": {"floor": {"Kd": 0.5}},
        "shapes": [{"type": "quad", "corner": [-500, 0, -500], "edge1": [0, 0, 1000], "edge2": [1000, 0, 0],
                    "material": "floor"}],
    }, SCENES / "irradiance.toml")
    img, _ = Renderer(scene).render(512, seed=1)
    px = img.reshape(-1, 3).astype(np.float64)
    mean, se = px.mean(0), px.std(0, ddof=1) / math.sqrt(len(px))
    assert np.all(np.abs(mean - expect) < Z * se + 1e-5), (mean, expect, se)


def _panel_scene(tmp_path: Path) -> Path:
    """Triangles of unequal areas and emissions plus two sphere lamps."""
    obj = tmp_path / "tris.obj"
    # a closed tetrahedron-like fan: four faces of very different areas
    obj.write_text("v 0 0 0\nv 2 0 0\nv 0 0.5 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    scene = tmp_path / "lights.toml"
    scene.write_text(f"""
[film]
width = 8
height = 8
[camera]
eye = [0, 1, 5]
target = [0, 0, 0]
fov = 40
[materials.warm]
emission = [3.0, 1.0, 0.2]
[materials.cold]
emission = [0.2, 0.5, 4.0]
[materials.dim]
emission = 0.3
[materials.grey]
Kd = 0.5
[[shapes]]
type = "mesh"
file = "{obj.name}"
material = "warm"
[[shapes]]
type = "mesh"
file = "{obj.name}"
scale = 0.5
translate = [0, 1, 0]
material = "cold"
[[shapes]]
type = "sphere"
center = [2, 2, 0]
radius = 0.3
material = "dim"
[[shapes]]
type = "sphere"
center = [-2, 2, 0]
radius = 0.1
material = "warm"
[[shapes]]
type = "quad"
corner = [-3, -1, -3]
edge1 = [0, 0, 6]
edge2 = [6, 0, 0]
material = "grey"
""")
    return scene


def test_light_selection_is_proportional_to_power(tmp_path):
    """Chi-square of 200k light choices against power = luminance x (pi area) for triangles and
    luminance x (4 pi^2 r^2) for spheres (computed here in float64, independently)."""
    scene = load_scene(_panel_scene(tmp_path))
    r = Renderer(scene, width=8, height=8)
    lights = jax.jit(light_table, static_argnums=3)(r.materials, r.geometry, r.light_spheres, "power")
    lum = scene.materials.emission.astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])
    s = scene.spheres
    sph = np.asarray(r.light_spheres)
    p_sph = lum[s.material[sph]] * 4 * math.pi ** 2 * s.radius[sph].astype(np.float64) ** 2
    tris = emissive_triangles(scene)
    v = scene.triangles.vertices[tris].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    p_tri = lum[scene.triangles.material[tris]] * math.pi * area
    power = np.concatenate([p_sph, p_tri])
    expect_p = power / power.sum()
    np.testing.assert_allclose(np.asarray(lights.prob), expect_p, rtol=1e-5)
    assert len(tris) == 8 and len(sph) == 2

    n = 200_000
    u = np.asarray(jax.random.uniform(jax.random.PRNGKey(5), (n,)))
    j = np.minimum(np.searchsorted(np.asarray(lights.cdf), u, side="right"), len(power) - 1)
    counts = np.bincount(j, minlength=len(power)).astype(np.float64)
    stat, dof, pval = chi2_test(counts, expect_p * n)
    assert pval > SIGNIFICANCE, (stat, dof, pval, counts, expect_p * n)

    uni = jax.jit(light_table, static_argnums=3)(r.materials, r.geometry, r.light_spheres, "uniform")
    np.testing.assert_allclose(np.asarray(uni.prob), 1.0 / len(power), rtol=1e-6)


def test_triangle_lights_light_the_floor(tmp_path):
    """Light sampling of the emissive triangles reaches the floor: NEE alone gives the same
    image as BSDF sampling alone (tile means within noise), and uniform selection too."""
    base = load_scene(_panel_scene(tmp_path))
    _assert_strategies_agree(base, [("power", "power"), ("nee", "power"), ("bsdf", "power"),
                                    ("power", "uniform")], size=8, tile=4, reps=6, spp=8)


def _assert_strategies_agree(scene, modes, size, tile, reps, spp, max_depth=None):
    """Tile means of R independent replicates per (mis, light_select), compared with the first
    mode's by z-scores; bound: Student's t with 2 (R - 1) dof at two-sided 1e-4 over all tests."""
    from dataclasses import replace

    k = size // tile
    tiles = {}
    for mis, sel in modes:
        sc = replace(scene, settings=replace(scene.settings, light_select=sel))
        r = Renderer(sc, width=size, height=size, mis=mis, max_depth=max_depth)
        imgs = np.stack([r.render(spp, seed=100 + i)[0] for i in range(reps)])
        assert np.all(np.isfinite(imgs))
        t = imgs.reshape(reps, k, tile, k, tile, 3).mean(axis=(2, 4))
        tiles[(mis, sel)] = (t.mean(0), t.std(0, ddof=1) / math.sqrt(reps))
    m0, s0 = tiles[modes[0]]
    n_tests = (len(modes) - 1) * k * k * 3
    bound = stats.t.ppf(1.0 - 1e-4 / (2 * n_tests), df=2 * (reps - 1))
    for key in modes[1:]:
        m, s = tiles[key]
        z = np.abs(m - m0) / np.sqrt(s * s + s0 * s0 + 1e-12)
        assert z.max() < bound, (key, float(z.max()), bound)


def _rough_materials(path: Path, alpha: float = 40.0) -> dict:
    """A bundled scene's materials with its near-smooth glass made rough (alpha 40): NEE alone
    cannot light what is seen through smooth glass within any sensible number of samples."""
    mats = tomllib.loads(path.read_text())["materials"]
    for m in mats.values():
        if "Kt" in m:
            m["alpha"] = alpha
    return mats


def _rough(path: Path):
    return parse_scene({**tomllib.loads(path.read_text()), "materials": _rough_materials(path)}, path)


@pytest.mark.slow
def test_mis_strategies_agree_on_the_sky_scene(tmp_path):
    """sky_glass.toml (glass made rough, see _rough) under its own map with the sun's disc
    clamped to radiance 20: BSDF sampling alone finds the unclamped sun (radiance 400 in 0.006
    sr) about once per tile and replicate, a tail that 6 replicates cannot estimate the
    variance of; the clamped map has the same structure (gradient, glow, bright disc)."""
    from glasspt.io import read_exr_rgb

    write_exr(tmp_path / "sky.exr", np.minimum(read_exr_rgb(SCENES / "sky.exr"), 20.0))
    scene = parse_scene({**tomllib.loads((SCENES / "sky_glass.toml").read_text()),
                         "materials": _rough_materials(SCENES / "sky_glass.toml")}, tmp_path / "sky_glass.toml")
    _assert_strategies_agree(scene, [("power", "power"), ("nee", "power"), ("bsdf", "power")],
                             size=16, tile=4, reps=6, spp=16, max_depth=6)


@pytest.mark.slow
def test_mis_strategies_agree_on_the_many_lights_room():
    """lamps_room.toml (glass made rough): the panel's triangles and the 100 lamps, by NEE alone,
    BSDF sampling alone and the power heuristic (uniform selection is compared in
    test_triangle_lights_light_the_floor)."""
    _assert_strategies_agree(_rough(SCENES / "lamps_room.toml"), [("power", "power"), ("nee", "power"),
                             ("bsdf", "power")], size=16, tile=4, reps=6, spp=16, max_depth=4)


def _rays_at_targets(tris, centers, radii, n, rng):
    """Rays from random points in the box of the shapes: a third aimed at random points on
    random triangles, a third at random points on random spheres, a third in random directions
    (target: nothing). Returns o, d (n, 3) and each ray's target as a hit's (kind, prim)."""
    pts = np.concatenate([tris.reshape(-1, 3), centers])
    o = pts.min(0) + rng.random((n, 3)) * (pts.max(0) - pts.min(0))
    which = rng.integers(0, 3, n)  # 0: nothing, 1: a sphere, 2: a triangle
    it, js = rng.integers(0, len(tris), n), rng.integers(0, len(radii), n)
    b = rng.random((n, 2))
    b = np.where(b.sum(1, keepdims=True) > 1, 1 - b, b)
    tri = tris[it]
    on_tri = tri[:, 0] + b[:, :1] * (tri[:, 1] - tri[:, 0]) + b[:, 1:] * (tri[:, 2] - tri[:, 0])
    w = rng.normal(size=(n, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    on_sphere = centers[js] + radii[js, None] * w
    target = np.where((which == 2)[:, None], on_tri, np.where((which == 1)[:, None], on_sphere, o + w))
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    kind = np.array([NONE, SPHERE, TRIANGLE], np.int32)[which]
    index = np.where(which == 2, it, np.where(which == 1, js, -1)).astype(np.int32)
    return o.astype(np.float32), d.astype(np.float32), kind, index


@pytest.mark.parametrize("name", ["lamps_room", "bunny_room"])
@pytest.mark.parametrize("backend", ["brute", "bvh", "embree"])
def test_shadow_query_agrees_with_the_closest_hit(name, backend):
    """``reaches_first`` (the shadow ray's occlusion query) says yes exactly when
    ``closest_hit`` finds the target first, on every mesh backend, but for a triangle target
    whose occluder lies within the shadow epsilon of it (a target point at the edge where
    another face meets it): those count as reached, by design."""
    if backend == "embree" and not embree_available():
        pytest.skip("embreex not installed")
    geo = device_geometry(load_scene(SCENES / f"{name}.toml"))
    tris, centers, radii = (np.asarray(a) for a in (geo.tri_vertices, geo.sphere_center, geo.sphere_radius))
    o, d, kind, index = _rays_at_targets(tris, centers, radii, 3000, np.random.default_rng(0))
    be = make_backend(backend, tris)
    got = jax.jit(jax.vmap(lambda *a: reaches_first(geo, be, *a)))(o, d, kind, index)
    hit = jax.jit(jax.vmap(lambda o, d: closest_hit(geo, be, o, d)))(o, d)
    first = (np.asarray(hit.kind) == kind) & ((kind == NONE) | (np.asarray(hit.prim) == index))
    assert 0.2 < first.mean() < 0.8
    v = tris[np.where(kind == TRIANGLE, index, 0)].astype(np.float64)
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    t_target = np.einsum("ij,ij->i", v[:, 0] - o, normal) / np.einsum("ij,ij->i", d, normal)
    in_band = (kind == TRIANGLE) & ~first & (np.asarray(hit.t) > (1.0 - SHADOW_EPS) * t_target * (1.0 - 1e-6))
    got = np.asarray(got)
    assert np.all(got[in_band]) and in_band.sum() < 0.01 * len(got)
    np.testing.assert_array_equal(got[~in_band], first[~in_band])


def test_radiance_scales_are_differentiable(tmp_path):
    """With the light choices held (``select`` = the base table) the render is linear in the
    sky's scale and in a triangle light's emission, so a forward-mode derivative along
    (1, 1, 1) equals the sum over channels of exact finite differences (f(x + x_c e_c) - f(x)) / x_c
    of the same paths, up to float rounding."""
    sky = tmp_path / "sky.exr"
    write_exr(sky, _test_texture(8))
    scene_file = _panel_scene(tmp_path)
    sky_table = f'[environment]\nfile = "{sky.name}"\nscale = 0.5\n[materials.warm]'
    text = scene_file.read_text().replace("[materials.warm]", sky_table)
    scene_file.write_text(text)
    scene = load_scene(scene_file)
    r = Renderer(scene, width=8, height=8, max_depth=3)
    base = r.materials
    for name in ("environment.emission", "cold.emission"):
        params = parse_params([name], scene.materials)
        x = np.asarray(base.emission[params[0].index])
        f = lambda th, params=params: r.render_jax(set_vector(base, params, th), spp=4, seed=3, select=base)  # noqa: E731
        th = jnp.asarray(x, jnp.float32)
        _, tangent = jax.jvp(f, (th,), (jnp.ones(3, jnp.float32),))
        expect = sum((f(th.at[c].add(x[c])) - f(th)) / x[c] for c in range(3))
        assert float(jnp.max(jnp.abs(expect))) > 1e-3, name
        np.testing.assert_allclose(np.asarray(tangent), np.asarray(expect), rtol=2e-3, atol=1e-5)


# --- scene-file errors -----------------------------------------------------------------------


def _scene_with_env(tmp_path: Path, env: str, extra: str = "") -> Path:
    p = tmp_path / "env.toml"
    p.write_text(f"""
[film]
width = 4
height = 4
[camera]
eye = [0, 0, 3]
target = [0, 0, 0]
fov = 40
[environment]
{env}
[materials.white]
Kd = 0.5
{extra}
[[shapes]]
type = "sphere"
center = [0, 0, 0]
radius = 1
material = "white"
""")
    return p


def _error(path: Path) -> str:
    with pytest.raises(SceneError) as info:
        load_scene(path)
    msg = str(info.value)
    assert "\n" not in msg
    return msg


def test_environment_file_errors(tmp_path):
    p = _scene_with_env(tmp_path, 'file = "missing.exr"')
    msg = _error(p)
    assert msg.startswith(f"{p}: environment.file: ") and "missing.exr" in msg and "not found" in msg

    write_exr(tmp_path / "square.exr", np.ones((8, 8, 3), np.float32))
    msg = _error(_scene_with_env(tmp_path, 'file = "square.exr"'))
    assert "environment.file" in msg and "equirectangular" in msg and "8x8" in msg

    neg = np.ones((4, 8, 3), np.float32)
    neg[1, 2, 0] = -0.5
    write_exr(tmp_path / "neg.exr", neg)
    msg = _error(_scene_with_env(tmp_path, 'file = "neg.exr"'))
    assert "environment.file" in msg and "1 negative" in msg

    write_exr(tmp_path / "black.exr", np.zeros((4, 8, 3), np.float32))
    assert "black everywhere" in _error(_scene_with_env(tmp_path, 'file = "black.exr"'))


def test_environment_nan_texels_are_an_error(tmp_path):
    import OpenEXR

    img = np.ones((4, 8), np.float32)
    img[2, 3] = np.nan
    chans = {c: img.copy() for c in "RGB"}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, chans).write(
        str(tmp_path / "nan.exr"))
    msg = _error(_scene_with_env(tmp_path, 'file = "nan.exr"'))
    assert "environment.file" in msg and "NaN" in msg


@pytest.mark.parametrize("env,field,words", [
    ("", "environment", "exactly one of file"),
    ('file = "a.exr"\nradiance = 1.0', "environment", "exactly one of file"),
    ("radiance = 0.0", "environment.radiance", "must emit"),
    ("radiance = -1.0", "environment.radiance", ">= 0"),
    ("radiance = 1.0\nscale = [1, 2]", "environment.scale", "3 components"),
    ("radiance = 1.0\nrotate = 5", "environment.rotate", "array of 3"),
    ("radiance = 1.0\nsize = 5", "environment.size", "unknown key"),
])
def test_environment_field_errors(tmp_path, env, field, words):
    msg = _error(_scene_with_env(tmp_path, env))
    assert f": {field}" in msg and words in msg, msg


def test_environment_material_name_is_reserved(tmp_path):
    msg = _error(_scene_with_env(tmp_path, "radiance = 1.0", "[materials.environment]\nKd = 0.1"))
    assert "materials.environment" in msg and "reserved" in msg


def test_emissive_mesh_of_zero_area_is_an_error(tmp_path):
    obj = tmp_path / "tiny.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    p = tmp_path / "zero.toml"
    p.write_text(f"""
[film]
width = 4
height = 4
[camera]
eye = [0, 0, 3]
target = [0, 0, 0]
fov = 40
[materials.lamp]
emission = 1.0
[[shapes]]
type = "mesh"
file = "{obj.name}"
scale = 1e-25
material = "lamp"
""")
    msg = _error(p)
    assert msg.startswith(f"{p}: shapes[0].file: ") and "zero area" in msg

    flat = tmp_path / "flat.obj"  # every face degenerate: rejected before placement
    flat.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    p.write_text(p.read_text().replace(obj.name, flat.name).replace("scale = 1e-25\n", ""))
    assert "only degenerate faces" in _error(p)


def test_environment_loads_and_scales(tmp_path):
    """A map read from file: its texels, rotation and scale row are what the file says."""
    tex = _test_texture(4)
    write_exr(tmp_path / "sky.exr", tex)
    s = load_scene(_scene_with_env(tmp_path, 'file = "sky.exr"\nscale = [1, 2, 3]\nrotate = [0, 90, 0]'))
    e = s.environment
    assert e is not None and e.file == "sky.exr"
    np.testing.assert_array_equal(e.texture, tex)
    np.testing.assert_array_equal(e.rotate, [0, 90, 0])
    assert s.materials.names[e.material] == "environment"
    np.testing.assert_array_equal(s.materials.emission[e.material], [1, 2, 3])


def test_samplers_have_finite_tangents_at_the_ends_of_their_uniforms(env):
    """A uniform of exactly 0 (the RNG can draw it) must not put a sqrt(0) in forward mode: the
    environment sampler at the pole (row 0, cos-theta position 0), a triangle point at u = 0 and
    the BSDF's diffuse direction at u = 0 all have finite tangents (zero tangents in, zero out)."""
    import jax.numpy as jnp

    from glasspt.bsdf import bsdf
    from glasspt.lights.triangle_light import sample_triangle_point

    u = jnp.array([0.0, 0.5, 0.0, 0.5], jnp.float32)
    _, t = jax.jvp(lambda x: sample_environment(env, x), (u,), (jnp.zeros(4),))
    assert np.all(np.isfinite(np.asarray(t)))
    tri = jnp.eye(3, dtype=jnp.float32)
    _, t = jax.jvp(lambda v: sample_triangle_point(v, jnp.zeros(2)), (tri,), (jnp.ones((3, 3)),))
    assert np.all(np.isfinite(np.asarray(t)))
    n = jnp.array([0.0, 0.0, 1.0])
    v = jnp.array([0.0, 0.6, 0.8])

    def diffuse(kd):
        mat = bsdf.SurfaceMaterial(kd, jnp.zeros(3), jnp.float32(1.0), jnp.zeros(3), jnp.float32(1.0))
        s = bsdf.sample(v, n, n, mat, jnp.array([0.1, 0.0, 0.3]), bsdf.BsdfConfig())
        return s.direction, s.f
    _, t = jax.jvp(diffuse, (jnp.full(3, 0.5),), (jnp.ones(3),))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in t)
