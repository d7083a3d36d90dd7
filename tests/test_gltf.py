"""glTF 2.0 import: a glass object read from glTF is the scene written as TOML, and every
unmappable feature is a one-line error (or a listed approximation)."""

from __future__ import annotations

import math

import numpy as np
import pygltflib
import pytest
import trimesh
from gltf_builder import GLASS_EXTENSIONS, glass_material, write_gltf

import glasspt
from glasspt.core.fields import MATERIAL_FIELDS
from glasspt.errors import SceneError
from glasspt.scene.gltf import SMOOTH_ALPHA, alpha_of_roughness

COMPANION = """
[film]
width = 20
height = 16

[render]
max_depth = 6

[materials.floor]
Kd = [0.6, 0.6, 0.5]

[materials.lamp]
emission = [8.0, 8.0, 7.0]

[[shapes]]
type = "quad"
corner = [-2.0, -0.4, -2.0]
edge1 = [0.0, 0.0, 4.0]
edge2 = [4.0, 0.0, 0.0]
material = "floor"

[[shapes]]
type = "sphere"
center = [0.5, 1.5, 0.8]
radius = 0.3
material = "lamp"
"""


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.35)
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)


@pytest.fixture
def glass_glb(tmp_path):
    v, f = _sphere()
    path = write_gltf(tmp_path / "ball.glb", [{"vertices": v, "faces": f, "material": 0, "name": "ball"}],
                      [glass_material()], camera={"yfov": 0.7, "aspect": 1.25, "translation": [0.0, 0.3, 2.5]},
                      extensions_used=GLASS_EXTENSIONS)
    (tmp_path / "ball.glb.toml").write_text(COMPANION)
    return path


def test_a_gltf_glass_object_is_the_same_scene_as_its_toml_and_renders_pixel_for_pixel(glass_glb, tmp_path):
    v, f = _sphere()
    trimesh.Trimesh(v.astype(np.float64), f, process=False).export(tmp_path / "ball.ply")
    kt = np.array([0.5, 0.8, 0.9]) ** (1.0 / 0.5)
    toml = COMPANION.replace("max_depth = 6", 'max_depth = 6\nndf = "ggx"') + f"""
[camera]
eye = [0.0, 0.3, 2.5]
target = [0.0, 0.3, 1.5]
fov = {math.degrees(0.7)!r}

[materials.glass]
Ks = 1.0
alpha = {SMOOTH_ALPHA!r}
Kt = [{float(kt[0])!r}, {float(kt[1])!r}, {float(kt[2])!r}]
ior = 1.4

[[shapes]]
type = "mesh"
file = "ball.ply"
normals = "face"
material = "glass"
"""
    (tmp_path / "ball.toml").write_text(toml)
    a = glasspt.load_scene(glass_glb)
    b = glasspt.load_scene(tmp_path / "ball.toml")
    assert a.materials.names == ["floor", "lamp", "glass"] == b.materials.names
    for key in MATERIAL_FIELDS:
        np.testing.assert_array_equal(getattr(a.materials, key), getattr(b.materials, key), err_msg=key)
    for key in ("eye", "target", "up"):
        np.testing.assert_array_equal(getattr(a.camera, key), getattr(b.camera, key), err_msg=key)
    assert a.camera.fov == b.camera.fov and a.settings == b.settings and a.film == b.film
    np.testing.assert_array_equal(a.triangles.vertices, b.triangles.vertices)
    np.testing.assert_array_equal(a.triangles.normals, b.triangles.normals)
    np.testing.assert_array_equal(a.triangles.smooth, b.triangles.smooth)
    img_a = glasspt.render(a, spp=2, seed=3, backend="brute")
    img_b = glasspt.render(b, spp=2, seed=3, backend="brute")
    assert np.any(img_a > 0)
    np.testing.assert_array_equal(img_a, img_b)


def test_node_transforms_and_gltf_with_a_data_uri(tmp_path):
    v, f = _sphere()
    q = [0.0, math.sin(0.3), 0.0, math.cos(0.3)]  # 0.6 rad about +Y
    mesh = {"vertices": v, "faces": f, "material": 0, "translation": [0.2, 0.1, -0.3], "rotation": q,
            "scale": [1.0, 2.0, 1.0], "normals": v / np.linalg.norm(v, axis=1, keepdims=True)}
    cam = {"yfov": 0.8, "translation": [0.0, 0.0, 3.0]}
    glb = write_gltf(tmp_path / "a.glb", [mesh], [glass_material()], cam, GLASS_EXTENSIONS)
    gltf = write_gltf(tmp_path / "a.gltf", [mesh], [glass_material()], cam, GLASS_EXTENSIONS)
    a, b = glasspt.load_scene(glb), glasspt.load_scene(gltf)
    np.testing.assert_array_equal(a.triangles.vertices, b.triangles.vertices)
    c, s = math.cos(0.6), math.sin(0.6)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    world = (v.astype(np.float64) * [1.0, 2.0, 1.0]) @ rot.T + [0.2, 0.1, -0.3]
    # every placed corner is one of the transformed vertices (repair may re-order faces)
    d = np.linalg.norm(a.triangles.vertices.reshape(-1, 1, 3) - world[None].astype(np.float32), axis=2)
    assert d.min(axis=1).max() < 1e-6
    assert a.triangles.smooth.all()  # NORMAL given: smooth shading
    assert (a.film.width, a.film.height) == (256, 256) and a.settings.ndf == "ggx"


def test_material_mapping():
    assert alpha_of_roughness(0.0) == SMOOTH_ALPHA
    w = 0.5 ** 2
    assert alpha_of_roughness(0.5) == pytest.approx(2.0 / w**2 - 2.0)
    # the width mapping of glasspt.bsdf.ndf gives back roughness^2
    assert math.sqrt(2.0 / (alpha_of_roughness(0.3) + 2.0)) == pytest.approx(0.09)


def test_opaque_emissive_and_clear_materials(tmp_path):
    v, f = _sphere()
    mats = [{"name": "gold.metal", "pbrMetallicRoughness": pygltflib.PbrMetallicRoughness(
                baseColorFactor=[1.0, 0.8, 0.3, 1.0], metallicFactor=0.5, roughnessFactor=0.5)},
            {"name": "lamp", "emissiveFactor": [1.0, 0.5, 0.25],
             "extensions": {"KHR_materials_emissive_strength": {"emissiveStrength": 4.0}}},
            {"name": "clear", "extensions": {"KHR_materials_transmission": {"transmissionFactor": 1.0},
                                             "KHR_materials_volume": {}},
             "pbrMetallicRoughness": pygltflib.PbrMetallicRoughness(metallicFactor=0.0)}]
    meshes = [{"vertices": v + [1.5 * k, 0, 0], "faces": f, "material": k} for k in range(3)]
    s = glasspt.load_scene(write_gltf(tmp_path / "m.glb", meshes, mats, {"yfov": 0.8, "translation": [0, 0, 5]}))
    m = s.materials
    gold = m.index("gold_metal")  # '.' would break MATERIAL.FIELD on the command line
    np.testing.assert_allclose(m.Kd[gold], [0.5, 0.4, 0.15], rtol=1e-6)
    np.testing.assert_allclose(m.Ks[gold], [0.52, 0.42, 0.17], rtol=1e-6)
    np.testing.assert_allclose(m.emission[m.index("lamp")], [4.0, 2.0, 1.0])
    clear = m.index("clear")
    np.testing.assert_array_equal(m.Kt[clear], [1.0, 1.0, 1.0])  # no attenuation distance: clear
    assert m.ior[clear] == pytest.approx(1.5) and m.Ks[clear].tolist() == [1.0, 1.0, 1.0]


def _one_material(tmp_path, material: dict, **kw):
    v, f = _sphere()
    return write_gltf(tmp_path / "x.glb", [{"vertices": v, "faces": f, "material": 0}], [material],
                      {"yfov": 0.8, "translation": [0, 0, 3]}, **kw)


@pytest.mark.parametrize("material, field, approximation", [
    ({"name": "g", "extensions": {"KHR_materials_transmission": {"transmissionFactor": 0.6},
                                  "KHR_materials_volume": {}},
      "pbrMetallicRoughness": pygltflib.PbrMetallicRoughness(metallicFactor=0.0)},
     "KHR_materials_transmission.transmissionFactor", "rounded to 1"),
    ({"name": "g", "extensions": {"KHR_materials_transmission": {"transmissionFactor": 1.0}},
      "pbrMetallicRoughness": pygltflib.PbrMetallicRoughness(metallicFactor=0.0)},
     "KHR_materials_volume", "treated as a solid"),
    ({"name": "g", "pbrMetallicRoughness": pygltflib.PbrMetallicRoughness(
        baseColorTexture=pygltflib.TextureInfo(index=0))},
     "pbrMetallicRoughness.baseColorTexture", "ignored"),
    ({"name": "g", "extensions": {"KHR_materials_clearcoat": {"clearcoatFactor": 1.0}}},
     "extensions.KHR_materials_clearcoat", "ignored"),
    ({"name": "g", "alphaMode": "BLEND"}, "alphaMode", "alpha ignored"),
])
def test_unmappable_features_fail_in_one_line_or_are_listed_with_approximate(tmp_path, material, field,
                                                                              approximation):
    path = _one_material(tmp_path, material)
    with pytest.raises(SceneError) as e:
        glasspt.load_scene(path)
    msg = str(e.value)
    assert str(path) in msg and field in msg and "materials[0] (g)" in msg and "\n" not in msg
    s = glasspt.load_scene(path, approximate=True)
    assert any(field in n and approximation in n for n in s.notes)


def test_bad_gltf_files(tmp_path):
    v, f = _sphere()
    no_camera = write_gltf(tmp_path / "nc.glb", [{"vertices": v, "faces": f, "material": None}], [])
    with pytest.raises(SceneError, match="no perspective camera"):
        glasspt.load_scene(no_camera)
    (tmp_path / "nc.glb.toml").write_text('[camera]\neye = [0, 0, 3]\ntarget = [0, 0, 0]\nfov = 40\n')
    s = glasspt.load_scene(no_camera)  # the companion gives the camera; the default glTF material
    assert s.materials.names == ["gltf_default"]
    corrupt = tmp_path / "bad.glb"
    corrupt.write_bytes(b"glTF\x02\x00\x00\x00garbage")
    with pytest.raises(SceneError, match="bad.glb"):
        glasspt.load_scene(corrupt)
    with pytest.raises(SceneError, match="glTF file not found"):
        glasspt.load_scene(tmp_path / "missing.glb")


def test_a_toml_scene_includes_a_gltf_object(glass_glb, tmp_path):
    (tmp_path / "room.toml").write_text(COMPANION + """
[camera]
eye = [0.0, 0.3, 2.5]
target = [0.0, 0.3, 0.0]
fov = 40.0

[[shapes]]
type = "gltf"
file = "ball.glb"
""")
    s = glasspt.load_scene(tmp_path / "room.toml")
    assert "glass" in s.materials.names and len(s.triangles.vertices) == 320
    assert s.camera.fov == 40.0  # the TOML's camera wins
    (tmp_path / "clash.toml").write_text(COMPANION.replace("materials.floor", "materials.glass").replace(
        '"floor"', '"glass"') + '[camera]\neye = [0, 0, 3]\ntarget = [0, 0, 0]\nfov = 40\n'
        '[[shapes]]\ntype = "gltf"\nfile = "ball.glb"\n')
    with pytest.raises(SceneError, match=r"shapes\[2\].file: glTF material 'glass'"):
        glasspt.load_scene(tmp_path / "clash.toml")


def test_cli_renders_a_glb(glass_glb, tmp_path, capsys):
    from glasspt.cli import main

    out = tmp_path / "ball.exr"
    assert main(["render", str(glass_glb), "-o", str(out), "--spp", "1", "--backend", "brute"]) == 0
    assert out.is_file() and out.with_suffix(".png").is_file()


# --- export -------------------------------------------------------------------------------

SCENES = __import__("pathlib").Path(__file__).resolve().parent.parent / "scenes"


@pytest.mark.parametrize("name", ["scene1", "scene2", "sky_glass", "lamps_room"])
def test_toml_writer_round_trips_the_bundled_scenes(name):
    import tomllib

    from glasspt.scene.export import to_toml

    data = tomllib.loads((SCENES / f"{name}.toml").read_text())
    assert tomllib.loads(to_toml(data)) == data


def test_write_scene_puts_the_fitted_values_into_a_toml_scene(tmp_path):
    from glasspt.scene.export import write_toml_values

    dest = write_toml_values(SCENES / "scene2.toml", tmp_path / "out" / "fitted.toml",
                             {"glass_pink": {"ior": 1.512, "Kt": [0.85, 0.12, 0.88]}})
    a, b = glasspt.load_scene(SCENES / "scene2.toml"), glasspt.load_scene(dest)  # mesh path still found
    k = a.materials.index("glass_pink")
    assert b.materials.ior[k] == np.float32(1.512)
    np.testing.assert_array_equal(b.materials.Kt[k], np.float32([0.85, 0.12, 0.88]))
    b.materials.ior[k], b.materials.Kt[k] = a.materials.ior[k], a.materials.Kt[k]
    for key in MATERIAL_FIELDS:
        np.testing.assert_array_equal(getattr(a.materials, key), getattr(b.materials, key))
    np.testing.assert_array_equal(a.triangles.vertices, b.triangles.vertices)


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_gltf_export_round_trip_and_fitted_values(glass_glb, tmp_path, suffix):
    from glasspt.scene.export import write_gltf_values

    (tmp_path / f"same{suffix}.toml").write_text(COMPANION)
    same = write_gltf_values(glass_glb, tmp_path / f"same{suffix}", {})
    a, b = glasspt.load_scene(glass_glb), glasspt.load_scene(same)
    for key in MATERIAL_FIELDS:
        np.testing.assert_array_equal(getattr(a.materials, key), getattr(b.materials, key), err_msg=key)
    np.testing.assert_array_equal(a.triangles.vertices, b.triangles.vertices)
    np.testing.assert_array_equal(a.camera.eye, b.camera.eye)

    (tmp_path / f"fitted{suffix}.toml").write_text(COMPANION)
    fitted = write_gltf_values(glass_glb, tmp_path / f"fitted{suffix}",
                               {"glass": {"ior": 1.613, "Kt": [0.3, 0.6, 0.7], "alpha": 1000.0}})
    c = glasspt.load_scene(fitted)
    k = c.materials.index("glass")
    assert c.materials.ior[k] == np.float32(1.613)
    np.testing.assert_allclose(c.materials.Kt[k], [0.3, 0.6, 0.7], rtol=1e-6)
    assert c.materials.alpha[k] == pytest.approx(1000.0, rel=1e-5)
    g = pygltflib.GLTF2().load(str(fitted)).materials[0].extensions
    assert g["KHR_materials_volume"]["attenuationDistance"] == 0.5  # the file's distance kept
    np.testing.assert_allclose(g["KHR_materials_volume"]["attenuationColor"], np.array([0.3, 0.6, 0.7]) ** 0.5)


@pytest.mark.slow
def test_fit_of_a_glb_writes_the_fitted_values_into_a_glb(glass_glb, tmp_path, capsys):
    """A short fit (no global step, at most 8 steps) from the command line: the written .glb
    reads back as the values the fit reported in its summary."""
    import json

    from glasspt.cli import main
    from glasspt.io.exr import write_exr

    scene = glasspt.load_scene(glass_glb)
    write_exr(tmp_path / "target.exr", glasspt.render(scene, spp=64, seed=9, backend="brute"))
    out = tmp_path / "fitted.glb"
    (tmp_path / "fitted.glb.toml").write_text(COMPANION)
    code = main(["fit", str(glass_glb), "--target", str(tmp_path / "target.exr"), "--fit", "glass.ior",
                 "--fit", "glass.Kt", "--init", "glass.ior=1.41", "--no-global-step", "--average", "2",
                 "--max-steps", "8", "--step-paths", "40000", "--backend", "brute", "--out", str(tmp_path / "o"),
                 "--write-gltf", str(out)])
    assert code == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())["parameters"]
    back = glasspt.load_scene(out)
    k = back.materials.index("glass")
    assert back.materials.ior[k] == pytest.approx(summary["glass.ior"]["value"], rel=1e-6)
    np.testing.assert_allclose(back.materials.Kt[k], [summary[f"glass.Kt[{c}]"]["value"] for c in range(3)],
                               rtol=1e-5)
    assert main(["fit", str(glass_glb), "--target", str(tmp_path / "target.exr"), "--fit", "floor.Kd",
                 "--write-gltf", str(out)]) == 2
    assert "--write-gltf: material 'floor' is not one of ball.glb's materials" in capsys.readouterr().err


@pytest.mark.slow
def test_a_loop_that_never_settles_reports_its_last_point_and_unknown_errors(glass_glb):
    """Every step capped (max_step of 0.01 step scales): no step is averaged, so the value is
    the last step's point (not the empty mean) and the errors are NaN, as the stop reason says."""
    scene = glasspt.load_scene(glass_glb)
    target = glasspt.render(scene, spp=16, seed=9, backend="brute")
    res = glasspt.fit(scene, target, ["glass.Kt"], init={"glass.Kt": 0.5}, global_step=False, average=2,
                      max_steps=5, max_step=0.01, step_paths=5000, backend="brute")
    assert res.stop_reason.startswith("--max-steps 5 reached before the loop settled")
    assert np.isnan(res.stderr).all()
    np.testing.assert_allclose(res.value, res.iterations[-1].theta, rtol=1e-6)
    assert np.all(np.abs(res.value - 0.5) > 0)  # it moved, by capped steps
