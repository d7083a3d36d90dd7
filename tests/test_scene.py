"""Scene loading: validation errors, shapes, mesh repair and transforms."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from glasspt.errors import SceneError
from glasspt.scene import RenderSettings, Scene, load_scene, parse_scene, rotation_matrix
from glasspt.scene.meshes import close_holes

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"
BUNNY_BOUNDS = np.array([[-0.09469, 0.032987, -0.061874], [0.061009, 0.187321, 0.0588]])

FILE = "dir/scene.toml"


def base() -> dict:
    """A minimal valid scene document."""
    return {
        "film": {"width": 8, "height": 6},
        "camera": {"eye": [0, 1, 3], "target": [0, 1, 0], "up": [0, 1, 0], "fov": 40.0},
        "materials": {
            "white": {"Kd": [0.5, 0.5, 0.5]},
            "glass": {"Ks": 1.0, "Kt": [0.9, 0.5, 0.1], "ior": 1.5, "alpha": 1e4},
        },
        "shapes": [
            {"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "glass"},
            {"type": "quad", "corner": [-1, 0, -1], "edge1": [0, 0, 2], "edge2": [2, 0, 0], "material": "white"},
        ],
    }


def error_of(data: dict, path: str | Path = FILE) -> SceneError:
    with pytest.raises(SceneError) as info:
        parse_scene(data, path)
    err = info.value
    assert err.file == str(path)
    assert str(err).startswith(str(path))
    assert "\n" not in str(err)
    return err


def expect(data: dict, field: str, *words: str) -> SceneError:
    err = error_of(data)
    assert err.field == field, str(err)
    assert f"{FILE}: {field}: " in str(err)
    for w in words:
        assert w in err.message, str(err)
    return err


def with_(path: str, value, data: dict | None = None) -> dict:
    """Copy of ``data`` (default :func:`base`) with the dotted ``path`` set (``None`` deletes).
    ``shapes[i]`` indexes the shape list."""
    d = copy.deepcopy(data if data is not None else base())
    parts = path.replace("]", "").replace("[", ".").split(".")
    node = d
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node.setdefault(p, {})
    last = parts[-1]
    if isinstance(node, list):
        node[int(last)] = value
    elif value is None:
        del node[last]
    else:
        node[last] = value
    return d


# --------------------------------------------------------------------------------------------
# a valid scene


def test_minimal_scene_parses_with_expected_arrays():
    s = parse_scene(base(), FILE)
    assert isinstance(s, Scene)
    assert s.path == Path(FILE)
    assert (s.film.width, s.film.height) == (8, 6)
    assert s.settings == RenderSettings()
    assert s.camera.fov == 40.0 and s.camera.eye.dtype == np.float32
    m = s.materials
    assert m.names == ["white", "glass"]
    for name in ("Kd", "Ks", "Kt", "emission"):
        assert getattr(m, name).shape == (2, 3) and getattr(m, name).dtype == np.float32
    assert m.alpha.shape == (2,) and m.ior.dtype == np.float32
    # defaults and grey colours
    np.testing.assert_array_equal(m.Ks[1], [1, 1, 1])
    np.testing.assert_array_equal(m.Kd[1], [0, 0, 0])
    assert m.alpha[0] == 1.0 and m.ior[0] == 1.0
    np.testing.assert_array_equal(m.emission, 0)
    assert s.spheres.center.shape == (1, 3) and s.spheres.material.dtype == np.int32
    assert s.spheres.material[0] == 1 and s.quads.material[0] == 0
    assert s.quads.corner.shape == (1, 3) and s.quads.edge1.dtype == np.float32
    assert s.triangles.vertices.shape == (0, 3, 3) and s.triangles.vertices.dtype == np.float32
    assert s.triangles.normals.shape == (0, 3, 3)
    assert s.triangles.material.shape == (0,) and s.triangles.material.dtype == np.int32
    assert s.triangles.smooth.shape == (0,) and s.triangles.smooth.dtype == bool
    assert s.meshes == []


def test_empty_groups_have_zero_rows():
    d = with_("shapes", [{"type": "quad", "corner": [0, 0, 0], "edge1": [1, 0, 0], "edge2": [0, 1, 0],
                          "material": "white"}])
    s = parse_scene(d, FILE)
    assert s.spheres.center.shape == (0, 3) and s.spheres.radius.shape == (0,)
    assert s.spheres.center.dtype == np.float32 and s.spheres.material.dtype == np.int32
    d = with_("shapes", [{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "white"}])
    s = parse_scene(d, FILE)
    assert s.quads.corner.shape == (0, 3) and s.quads.material.shape == (0,)


def test_render_settings_and_optional_fields():
    d = base()
    d["render"] = {"spp": 4, "max_depth": 16, "seed": 7, "mis": "balance", "rr_depth": 0, "ndf": "ggx",
                   "fresnel": "exact", "mesh_backend": "brute"}
    d["camera"].pop("up")
    d["materials"]["lamp"] = {"emission": [15, 20.5, 0]}
    d["shapes"][0]["name"] = "ball"
    s = parse_scene(d, FILE)
    assert s.settings == RenderSettings(4, 16, 7, "balance", 0, "ggx", "exact", "brute")
    np.testing.assert_array_equal(s.camera.up, [0, 1, 0])
    np.testing.assert_array_equal(s.materials.emission[2], [15, 20.5, 0])
    assert isinstance(s.settings.spp, int)


def test_ints_accepted_for_floats():
    d = with_("camera.fov", 45)
    d = with_("materials.glass.ior", 2, d)
    s = parse_scene(d, FILE)
    assert s.camera.fov == 45.0 and isinstance(s.camera.fov, float)
    assert s.materials.ior[1] == 2.0


# --------------------------------------------------------------------------------------------
# validation errors


@pytest.mark.parametrize(
    "path, value, field, words",
    [
        # unknown keys, at every level
        ("colour", 1, "colour", ["unknown key"]),
        ("film.depth", 3, "film.depth", ["unknown key"]),
        ("camera.aperture", 0.1, "camera.aperture", ["unknown key"]),
        ("render.samples", 4, "render.samples", ["unknown key"]),
        ("materials.glass.roughness", 0.1, "materials.glass.roughness", ["unknown key"]),
        ("shapes[0].radius2", 1.0, "shapes[0].radius2", ["unknown key"]),
        ("shapes[0].corner", [0, 0, 0], "shapes[0].corner", ["unknown key"]),  # quad key on a sphere
        # missing fields
        ("film", None, "film", ["missing"]),
        ("film.width", None, "film.width", ["missing"]),
        ("camera", None, "camera", ["missing"]),
        ("camera.eye", None, "camera.eye", ["missing"]),
        ("camera.fov", None, "camera.fov", ["missing"]),
        ("shapes", None, "shapes", ["at least one"]),
        ("shapes", [], "shapes", ["at least one"]),
        ("shapes[0].radius", None, "shapes[0].radius", ["missing"]),
        ("shapes[0].material", None, "shapes[0].material", ["missing"]),
        ("shapes[0].type", None, "shapes[0].type", ["missing"]),
        ("shapes[1].edge2", None, "shapes[1].edge2", ["missing"]),
        # mistyped
        ("film.width", "256", "film.width", ["integer", "string"]),
        ("film.width", 256.0, "film.width", ["integer"]),
        ("film.height", True, "film.height", ["integer", "boolean"]),
        ("film", [1, 2], "film", ["table"]),
        ("camera.fov", "40", "camera.fov", ["number", "string"]),
        ("camera.fov", True, "camera.fov", ["number", "boolean"]),
        ("camera.eye", "origin", "camera.eye", ["array"]),
        ("camera.eye", [0, "1", 3], "camera.eye[1]", ["number"]),
        ("camera.eye", [0, False, 3], "camera.eye[1]", ["number", "boolean"]),
        ("render.spp", 1.5, "render.spp", ["integer"]),
        ("render.mis", "fancy", "render.mis", ["power", "balance", "nee", "bsdf"]),
        ("render.ndf", 3, "render.ndf", ["string"]),
        ("render.fresnel", "fast", "render.fresnel", ["schlick"]),
        ("render.mesh_backend", "gpu", "render.mesh_backend", ["embree"]),
        ("render.side_normal", "vertex", "render.side_normal", ["geometric", "shading"]),
        ("materials", [1], "materials", ["table"]),
        ("materials.glass", 1.5, "materials.glass", ["table"]),
        ("materials.glass.ior", "1.5", "materials.glass.ior", ["number", "string"]),
        ("materials.glass.Kd", "red", "materials.glass.Kd", ["colour"]),
        ("materials.glass.Kd", True, "materials.glass.Kd", ["colour", "boolean"]),
        ("shapes[0].type", "cone", "shapes[0].type", ["sphere", "quad", "box", "mesh"]),
        ("shapes[0].radius", "1", "shapes[0].radius", ["number"]),
        ("shapes[0].material", 0, "shapes[0].material", ["string"]),
        ("shapes[0].name", 3, "shapes[0].name", ["string"]),
        ("shapes[0]", "sphere", "shapes[0]", ["table"]),
        ("shapes", {"type": "sphere"}, "shapes", ["array"]),
        # vectors of the wrong length
        ("camera.eye", [0, 1], "camera.eye", ["3 components", "got 2"]),
        ("camera.target", [0, 1, 0, 1], "camera.target", ["3 components", "got 4"]),
        ("shapes[0].center", [0, 0], "shapes[0].center", ["3 components"]),
        ("materials.white.Kd", [0.5, 0.5], "materials.white.Kd", ["3 components"]),
        # ranges
        ("film.width", 0, "film.width", [">= 1"]),
        ("film.height", -3, "film.height", [">= 1"]),
        ("camera.fov", 0, "camera.fov", ["> 0"]),
        ("camera.fov", 180, "camera.fov", ["< 180"]),
        ("camera.fov", -10.0, "camera.fov", ["> 0"]),
        ("camera.up", [0, 0, 0], "camera.up", ["zero"]),
        ("camera.up", [0, 0, -2], "camera.up", ["parallel"]),
        ("camera.target", [0, 1, 3], "camera.target", ["differ"]),
        ("render.spp", 0, "render.spp", [">= 1"]),
        ("render.max_depth", 0, "render.max_depth", [">= 1"]),
        ("render.rr_depth", -1, "render.rr_depth", [">= 0"]),
        ("render.seed", -1, "render.seed", [">= 0"]),
        ("render.seed", 2**32, "render.seed", ["< 4294967296"]),
        ("materials.glass.ior", 0, "materials.glass.ior", ["> 0", "got 0"]),
        ("materials.glass.ior", -1.0, "materials.glass.ior", ["> 0", "got -1"]),
        ("materials.glass.alpha", -1.0, "materials.glass.alpha", [">= 0"]),
        ("materials.white.Kd", [0.5, 1.2, 0.5], "materials.white.Kd[1]", ["[0, 1]", "1.2"]),
        ("materials.white.Kd", -0.1, "materials.white.Kd", ["[0, 1]"]),
        ("materials.white.Ks", 1.01, "materials.white.Ks", ["[0, 1]"]),
        ("materials.glass.Kt", [0.9, -0.1, 0.1], "materials.glass.Kt[1]", ["[0, 1]"]),
        ("materials.white.emission", [1, -1, 1], "materials.white.emission[1]", [">= 0"]),
        ("shapes[0].radius", -1.0, "shapes[0].radius", ["> 0"]),
        ("shapes[0].radius", 0, "shapes[0].radius", ["> 0"]),
        ("shapes[1].edge2", [0, 0, 4], "shapes[1].edge2", ["degenerate"]),
        ("shapes[1].edge1", [0, 0, 0], "shapes[1].edge2", ["degenerate"]),
        # unknown material
        ("shapes[1].material", "steel", "shapes[1].material", ["unknown material", "steel", "white, glass"]),
        # non-finite and overflowing numbers
        ("camera.fov", math.nan, "camera.fov", ["finite"]),
        ("camera.eye", [0, math.inf, 3], "camera.eye[1]", ["finite"]),
        ("materials.glass.ior", math.nan, "materials.glass.ior", ["finite"]),
        ("materials.white.emission", math.inf, "materials.white.emission", ["finite"]),
        ("shapes[0].radius", -math.inf, "shapes[0].radius", ["finite"]),
        ("shapes[0].center", [1e39, 0, 0], "shapes[0].center[0]", ["float32"]),
        ("materials.white.alpha", 10**400, "materials.white.alpha", ["finite"]),
    ],
)
def test_validation_errors(path, value, field, words):
    expect(with_(path, value), field, *words)


def test_emission_above_one_is_fine():
    s = parse_scene(with_("materials.white.emission", [50.0, 1.5, 0]), FILE)
    np.testing.assert_array_equal(s.materials.emission[0], [50, 1.5, 0])


def test_unknown_material_with_no_materials():
    d = base()
    del d["materials"]
    expect(d, "shapes[0].material", "unknown material", "none defined")


def test_box_errors():
    box = {"type": "box", "min": [0, 0, 0], "max": [1, 1, 1], "material": "white"}
    expect(with_("shapes", [dict(box, max=[1, 0, 1])]), "shapes[0].max", "axis y")
    expect(with_("shapes", [dict(box, rotate=[0, 90])]), "shapes[0].rotate", "3 components")
    expect(with_("shapes", [dict(box, edge1=[1, 0, 0])]), "shapes[0].edge1", "unknown key")


def test_mesh_field_errors(tmp_path):
    mesh = {"type": "mesh", "file": "cube.obj", "material": "white"}
    path = tmp_path / "s.toml"

    def err(shape) -> SceneError:
        with pytest.raises(SceneError) as info:
            parse_scene(with_("shapes", [shape]), path)
        return info.value

    e = err({k: v for k, v in mesh.items() if k != "file"})
    assert e.field == "shapes[0].file" and "missing" in e.message
    e = err(dict(mesh, scale=0))
    assert e.field == "shapes[0].scale" and "non-zero" in e.message
    e = err(dict(mesh, scale=[1, 1]))
    assert e.field == "shapes[0].scale"
    e = err(dict(mesh, scale="big"))
    assert e.field == "shapes[0].scale" and "number" in e.message
    e = err(dict(mesh, normals="smooth"))
    assert e.field == "shapes[0].normals" and "vertex" in e.message
    e = err(dict(mesh, translate=[0, 0, math.nan]))
    assert e.field == "shapes[0].translate[2]"
    e = err(dict(mesh, file=""))
    assert e.field == "shapes[0].file"


# --------------------------------------------------------------------------------------------
# files


def test_load_scene_file_errors(tmp_path):
    with pytest.raises(SceneError) as info:
        load_scene(tmp_path / "nope.toml")
    assert info.value.file == str(tmp_path / "nope.toml") and "not found" in info.value.message

    bad = tmp_path / "bad.toml"
    bad.write_text("[film]\nwidth = = 3\n")
    with pytest.raises(SceneError) as info:
        load_scene(bad)
    assert info.value.field == "" and info.value.message.startswith("invalid TOML: ")
    assert str(info.value).startswith(f"{bad}: invalid TOML: ")
    assert "\n" not in str(info.value)

    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(SceneError) as info:
        load_scene(binary)
    assert info.value.message.startswith("invalid TOML")

    with pytest.raises(SceneError) as info:
        load_scene(tmp_path)
    assert "directory" in info.value.message


def test_toml_nan_is_rejected(tmp_path):
    p = tmp_path / "nan.toml"
    p.write_text(
        """
[film]
width = 4
height = 4
[camera]
eye = [0, 0, 3]
target = [0, 0, 0]
fov = nan
[materials.m]
Kd = 0.5
[[shapes]]
type = "sphere"
center = [0, 0, 0]
radius = 1
material = "m"
"""
    )
    with pytest.raises(SceneError) as info:
        load_scene(p)
    assert str(info.value) == f"{p}: camera.fov: must be finite (got nan)"


@pytest.mark.parametrize("name", sorted(p.name for p in SCENES.glob("*.toml")))
def test_bundled_scenes_load(name):
    s = load_scene(SCENES / name)
    assert s.film.width >= 1
    assert len(s.spheres.radius) + len(s.quads.corner) + len(s.triangles.vertices) > 0
    for m in s.meshes:
        assert m.watertight


def test_expected_bundled_scenes_exist():
    names = {p.name for p in SCENES.glob("*.toml")}
    assert {"room.toml", "bunny_room.toml", "scene1.toml", "scene2.toml", "scene3.toml", "furnace.toml"} <= names
    assert (SCENES / "CREDITS.md").read_text().count("Greg Turk and Marc Levoy") == 1


def test_room_walls_face_inward():
    s = load_scene(SCENES / "room.toml")
    centre = np.array([0.0, 1.0, 0.0])
    wall_materials = [s.materials.index(n) for n in ("white", "red", "green", "floor")]
    walls = np.flatnonzero(np.isin(s.quads.material, wall_materials))
    assert len(walls) == 5
    for q in walls:
        n = np.cross(s.quads.edge1[q], s.quads.edge2[q])
        mid = s.quads.corner[q] + 0.5 * (s.quads.edge1[q] + s.quads.edge2[q])
        assert np.dot(n, centre - mid) > 0


# --------------------------------------------------------------------------------------------
# boxes and rotations


def test_rotation_order_x_then_y_then_z():
    r = rotation_matrix([90, 90, 0])
    np.testing.assert_allclose(r @ [0, 1, 0], [1, 0, 0], atol=1e-12)  # X: y -> z, then Y: z -> x
    np.testing.assert_allclose(rotation_matrix([0, 0, 90]) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rotation_matrix([90, 0, 0]) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(rotation_matrix([0, 90, 0]) @ [0, 0, 1], [1, 0, 0], atol=1e-12)


@pytest.mark.parametrize("rotate", [None, [0, 0, 0], [30, 45, 60], [90, 0, 0]])
def test_box_becomes_six_outward_quads(rotate):
    box = {"type": "box", "min": [-1, 0, 2], "max": [1, 0.5, 5], "material": "white"}
    if rotate is not None:
        box["rotate"] = rotate
    s = parse_scene(with_("shapes", [box]), FILE)
    q = s.quads
    assert q.corner.shape == (6, 3) and np.all(q.material == 0)
    centre = np.array([0, 0.25, 3.5])
    n = np.cross(q.edge1, q.edge2)
    mids = q.corner + 0.5 * (q.edge1 + q.edge2)
    assert np.all(np.einsum("ij,ij->i", n, mids - centre) > 0)
    # the six face centres are the centre +- the rotated half extents
    r = rotation_matrix(rotate or [0, 0, 0])
    half = r @ np.diag([1.0, 0.25, 1.5])
    expected = np.concatenate([centre + half.T, centre - half.T])
    got = np.sort(np.round(mids, 4), axis=0)
    np.testing.assert_allclose(got, np.sort(np.round(expected, 4), axis=0), atol=1e-4)
    # areas add up to the box's surface
    area = np.linalg.norm(n, axis=1).sum()
    assert area == pytest.approx(2 * (2 * 0.5 + 2 * 3 + 0.5 * 3), rel=1e-6)


# --------------------------------------------------------------------------------------------
# meshes


CUBE_V = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
CUBE_F = [  # outward, 1-based
    (1, 3, 2), (1, 4, 3),  # z = 0
    (5, 6, 7), (5, 7, 8),  # z = 1
    (1, 2, 6), (1, 6, 5),  # y = 0
    (4, 8, 7), (4, 7, 3),  # y = 1
    (1, 5, 8), (1, 8, 4),  # x = 0
    (2, 3, 7), (2, 7, 6),  # x = 1
]


def write_obj(path: Path, faces=CUBE_F, vertices=CUBE_V, normals: list | None = None) -> Path:
    lines = [f"v {x} {y} {z}" for x, y, z in vertices]
    if normals is not None:
        lines += [f"vn {x} {y} {z}" for x, y, z in normals]
        lines += ["f " + " ".join(f"{i}//{i}" for i in f) for f in faces]
    else:
        lines += ["f " + " ".join(str(i) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def mesh_scene(tmp_path: Path, **shape) -> Scene:
    d = base()
    d["shapes"] = [dict({"type": "mesh", "file": "cube.obj", "material": "white"}, **shape)]
    return parse_scene(d, tmp_path / "scene.toml")


def signed_volume(tri: np.ndarray) -> float:
    t = tri.astype(np.float64)
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def face_normals(tri: np.ndarray) -> np.ndarray:
    t = tri.astype(np.float64)
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test_mesh_cube_loads_outward(tmp_path):
    write_obj(tmp_path / "cube.obj")
    s = mesh_scene(tmp_path)
    t = s.triangles
    assert t.vertices.shape == (12, 3, 3) and t.vertices.dtype == np.float32
    assert t.normals.shape == (12, 3, 3) and t.normals.dtype == np.float32
    assert np.all(t.material == 0) and np.all(t.smooth)
    assert signed_volume(t.vertices) == pytest.approx(1.0)
    np.testing.assert_allclose(np.linalg.norm(t.normals, axis=-1), 1.0, atol=1e-6)
    # smooth normals of a cube point out of it
    centre = np.array([0.5, 0.5, 0.5])
    assert np.all(np.einsum("tkc,tkc->tk", t.normals, t.vertices - centre) > 0)
    info = s.meshes[0]
    assert info.file == str(tmp_path / "cube.obj")
    assert (info.triangles, info.watertight, info.holes_filled, info.had_vertex_normals) == (12, True, 0, False)


def test_mesh_inverted_and_holed_cube_is_repaired(tmp_path):
    faces = [f[::-1] for f in CUBE_F[:-2]]  # all inward, and the x = 1 side missing
    faces[3] = CUBE_F[3]  # one face outward: inconsistent winding
    write_obj(tmp_path / "cube.obj", faces=faces)
    s = mesh_scene(tmp_path)
    info = s.meshes[0]
    assert info.holes_filled == 1 and info.watertight
    assert info.triangles == 10 + 4  # a fan of 4 triangles about the centre of the hole
    assert signed_volume(s.triangles.vertices) == pytest.approx(1.0)
    mids = s.triangles.vertices.mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", face_normals(s.triangles.vertices), mids - 0.5) > 0)


def test_mesh_duplicate_vertices_and_degenerate_faces(tmp_path):
    # every face gets its own three vertices (an unwelded "triangle soup"), plus junk faces
    verts, faces = [], []
    for f in CUBE_F:
        faces.append(tuple(len(verts) + k + 1 for k in range(3)))
        verts += [CUBE_V[i - 1] for i in f]
    faces += [(1, 1, 2), (1, 2, 2)]  # degenerate (repeated vertex)
    verts += [(0, 0, 0), (0.5, 0, 0), (1, 0, 0)]
    faces += [(len(verts) - 2, len(verts) - 1, len(verts))]  # degenerate (collinear)
    faces += [faces[0]]  # duplicate
    write_obj(tmp_path / "cube.obj", faces=faces, vertices=verts)
    s = mesh_scene(tmp_path)
    assert s.meshes[0].triangles == 12 and s.meshes[0].watertight and s.meshes[0].holes_filled == 0


def test_close_holes_winding_matches_neighbours():
    # a square of two triangles has one boundary loop of 4 edges
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    v2, f2, holes = close_holes(v, f)
    assert holes == 1 and len(v2) == 5 and len(f2) == 6
    np.testing.assert_allclose(v2[4], [0.5, 0.5, 0])
    # each undirected edge now used twice, each directed edge once: consistent winding
    e = np.concatenate([f2[:, [0, 1]], f2[:, [1, 2]], f2[:, [2, 0]]])
    assert len({tuple(x) for x in e}) == len(e)
    assert len({tuple(sorted(x)) for x in e}) == len(e) // 2


def test_mesh_transform_scale_rotate_translate(tmp_path):
    write_obj(tmp_path / "cube.obj")
    s = mesh_scene(tmp_path, scale=[2, 3, 4], translate=[10, 20, 30])
    v = s.triangles.vertices.reshape(-1, 3)
    np.testing.assert_allclose(v.min(0), [10, 20, 30])
    np.testing.assert_allclose(v.max(0), [12, 23, 34])
    assert signed_volume(s.triangles.vertices) == pytest.approx(24.0)
    # rotate 90 about Z after scaling: x extent [0, 2] -> y, y extent [0, 3] -> -x
    s = mesh_scene(tmp_path, scale=[2, 3, 4], rotate=[0, 0, 90], translate=[1, 0, 0])
    v = s.triangles.vertices.reshape(-1, 3)
    np.testing.assert_allclose(v.min(0), [-2, 0, 0], atol=1e-6)
    np.testing.assert_allclose(v.max(0), [1, 2, 4], atol=1e-6)
    s = mesh_scene(tmp_path, scale=0.5)
    np.testing.assert_allclose(s.triangles.vertices.reshape(-1, 3).max(0), [0.5, 0.5, 0.5])


def test_mesh_mirror_scale_keeps_outward_winding(tmp_path):
    write_obj(tmp_path / "cube.obj")
    s = mesh_scene(tmp_path, scale=[-1, 1, 1])
    assert signed_volume(s.triangles.vertices) == pytest.approx(1.0)
    centre = np.array([-0.5, 0.5, 0.5])
    assert np.all(np.einsum("tkc,tkc->tk", s.triangles.normals, s.triangles.vertices - centre) > 0)


def test_mesh_face_normals_mode(tmp_path):
    write_obj(tmp_path / "cube.obj")
    s = mesh_scene(tmp_path, normals="face", rotate=[10, 20, 30])
    t = s.triangles
    assert not np.any(t.smooth)
    fn = face_normals(t.vertices)
    for k in range(3):
        np.testing.assert_allclose(t.normals[:, k], fn, atol=1e-6)


def test_mesh_file_normals_use_inverse_transpose(tmp_path):
    # cube corner normals tilted towards +x, so they differ from computed ones
    raw = 2 * (np.array(CUBE_V, float) - 0.5) + [0.5, 0.2, 0.0]
    file_n = raw / np.linalg.norm(raw, axis=1, keepdims=True)
    write_obj(tmp_path / "cube.obj", normals=[tuple(n) for n in file_n])
    s = mesh_scene(tmp_path, scale=[1, 2, 4], translate=[5, 0, 0])
    assert s.meshes[0].had_vertex_normals
    expected = file_n / [1, 2, 4]
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    # match each corner to its file vertex by position
    v = s.triangles.vertices.reshape(-1, 3).astype(np.float64)
    idx = [CUBE_V.index(tuple(int(round(c)) for c in (p - [5, 0, 0]) / [1, 2, 4])) for p in v]
    np.testing.assert_allclose(s.triangles.normals.reshape(-1, 3), expected[idx], atol=1e-6)


def test_mesh_file_errors(tmp_path):
    def err(content: bytes | None, name: str = "cube.obj") -> SceneError:
        if content is not None:
            (tmp_path / name).write_bytes(content)
        with pytest.raises(SceneError) as info:
            mesh_scene(tmp_path, file=name)
        e = info.value
        assert e.field == "shapes[0].file" and e.file == str(tmp_path / "scene.toml")
        assert "\n" not in str(e)
        return e

    assert "not found" in err(None, "missing.obj").message
    assert "no triangle faces" in err(b"").message
    assert "no triangle faces" in err(b"v 0 0 0\nv 1 0 0\nv 0 1 0\n").message
    assert "no triangle faces" in err(b"this is not a mesh\n", "junk.obj").message
    assert "non-finite" in err(b"v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n").message
    assert "degenerate" in err(b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n").message
    e = err(b"\x00\x01binary junk", "junk.ply")
    assert "cannot read mesh" in e.message or "no triangle faces" in e.message
    assert "cannot read mesh" in err(b"whatever", "mesh.unknownformat").message
    (tmp_path / "adir.obj").mkdir()
    assert "not a file" in err(None, "adir.obj").message


# --------------------------------------------------------------------------------------------
# the Stanford bunny (parsed once per session)


@pytest.fixture(scope="module")
def bunny_scene() -> Scene:
    return load_scene(SCENES / "bunny_room.toml")


def test_bunny_repaired_watertight_outward(bunny_scene):
    (info,) = bunny_scene.meshes
    assert info.watertight and info.holes_filled == 5 and not info.had_vertex_normals
    t = bunny_scene.triangles
    assert info.triangles == len(t.vertices) > 69000
    assert signed_volume(t.vertices) > 0
    # shading normals agree with the (outward) face normals almost everywhere
    dots = np.einsum("tkc,tc->tk", t.normals.astype(np.float64), face_normals(t.vertices))
    assert np.mean(dots > 0) > 0.999
    np.testing.assert_allclose(np.linalg.norm(t.normals, axis=-1), 1.0, atol=1e-5)


def test_bunny_placement(bunny_scene):
    t = bunny_scene.triangles
    mesh = np.flatnonzero(t.material == bunny_scene.materials.index("bunny"))
    v = t.vertices[mesh].reshape(-1, 3)
    scale, translate = 6.0, np.array([0.10, 0.1521, -0.35])
    np.testing.assert_allclose(v.min(0), BUNNY_BOUNDS[0] * scale + translate, atol=1e-4)
    np.testing.assert_allclose(v.max(0), BUNNY_BOUNDS[1] * scale + translate, atol=1e-4)
    assert v.min(0)[1] == pytest.approx(0.35, abs=1e-3)  # on the table top


def test_mesh_inverted_file_normals_are_flipped_out(tmp_path):
    inward = -(np.array(CUBE_V, float) - 0.5)
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    write_obj(tmp_path / "cube.obj", faces=[f[::-1] for f in CUBE_F], normals=[tuple(n) for n in inward])
    s = mesh_scene(tmp_path)
    t = s.triangles
    assert s.meshes[0].had_vertex_normals
    assert signed_volume(t.vertices) == pytest.approx(1.0)
    assert np.all(np.einsum("tkc,tkc->tk", t.normals, t.vertices - 0.5) > 0)


# --------------------------------------------------------------------------------------------
# dielectric shapes must not overlap, touch or nest


def glass_scene(tmp_path: Path, *shapes: dict) -> dict:
    """:func:`base` with these shapes after its glass sphere (r = 1 at the origin) and floor."""
    d = base()
    d["materials"]["clear"] = {"Ks": 1.0, "Kt": 1.0, "ior": 1.33}
    d["shapes"] += list(shapes)
    return d


def sphere(center, radius, material="clear", **kw) -> dict:
    return dict({"type": "sphere", "center": list(center), "radius": radius, "material": material}, **kw)


def cube(translate=(0, 0, 0), scale=1.0, rotate=(0, 0, 0), material="clear", **kw) -> dict:
    return dict({"type": "mesh", "file": "cube.obj", "material": material, "translate": list(translate),
                 "scale": scale, "rotate": list(rotate)}, **kw)


SUFFIX = ": dielectric shapes must not overlap, touch or nest (each is rendered as its own medium in air)"


@pytest.mark.parametrize("shape, message", [
    (sphere([1.5, 0, 0], 1.0, name="b"), 'sphere "b" overlaps shapes[0] (sphere)'),
    (sphere([0.2, 0, 0], 0.5), "sphere is inside shapes[0] (sphere)"),
    (sphere([0, 0, 0], 1.0), "sphere overlaps shapes[0] (sphere)"),  # the same sphere twice
    (sphere([0.5, 0, 0], 3.0), "sphere contains shapes[0] (sphere)"),
    (sphere([0, 0, 1.25], 0.25), "sphere overlaps shapes[0] (sphere)"),  # touching from outside
    (sphere([0, 0.75, 0], 0.25), "sphere overlaps shapes[0] (sphere)"),  # touching from inside
    (cube([0.5, -0.5, -0.5]), "mesh overlaps shapes[0] (sphere)"),
    (cube([-0.25, -0.25, -0.25], 0.5), "mesh is inside shapes[0] (sphere)"),
    (cube([-2, -2, -2], 4.0), "mesh contains shapes[0] (sphere)"),
    ({"type": "box", "min": [-3, -3, -3], "max": [3, 3, 3], "material": "clear", "name": "tank"},
     'box "tank" contains shapes[0] (sphere)'),
    ({"type": "box", "min": [0.9, -0.1, -0.1], "max": [2, 0.1, 0.1], "material": "clear"},
     "box overlaps shapes[0] (sphere)"),
])
def test_dielectrics_that_meet_or_nest_are_an_error(tmp_path, shape, message):
    write_obj(tmp_path / "cube.obj")
    err = error_of(glass_scene(tmp_path, shape), tmp_path / "scene.toml")
    assert str(err) == f"{tmp_path / 'scene.toml'}: shapes[2]: {message}{SUFFIX}"


@pytest.mark.parametrize("shape", [
    sphere([2.001, 0, 0], 1.0),  # a gap of 1e-3
    sphere([0, 0.5, 0], 2.0, material="white"),  # a glass sphere inside an opaque one
    sphere([0, 0, 0], 0.5, material="white"),  # an opaque sphere inside the glass
    cube([0.75, 0.75, -0.5]),  # bounds overlap the sphere's; the nearest corner lies 0.06 outside
    cube([1.1, 0.385, -0.5], rotate=(0, 0, 45)),  # likewise; its edge x + y = 1.485 lies 0.05 outside
])
def test_dielectrics_apart_load(tmp_path, shape):
    write_obj(tmp_path / "cube.obj")
    parse_scene(glass_scene(tmp_path, shape), tmp_path / "scene.toml")


@pytest.mark.parametrize("second, how", [
    (cube([0.5, 0.5, 0.5]), "overlaps"),
    (cube([1.0, 0.0, 0.0]), "overlaps"),  # sharing a face
    (cube([1.0, 1.0, 1.0]), "overlaps"),  # sharing a corner
    (cube([0.25, 0.25, 0.25], 0.5), "is inside"),
    (cube([-1, -1, -1], 3.0), "contains"),
    (cube([1.0 + 1e-4, 0.0, 0.0]), None),
    (cube([1.55, 0.5, 0.0], rotate=(0, 0, 45)), None),  # bounds overlap, the faces do not meet
    (cube([1.45, 0.5, 0.0], rotate=(0, 0, 45)), "overlaps"),
])
def test_dielectric_meshes_meet_at_triangle_level(tmp_path, second, how):
    """Two glass cubes (the first at [0, 1]^3): whatever their bounds, only triangles that meet
    (or a cube inside the other) make an error. The cube turned 45 deg about z (about the
    origin) and moved by (1.55, 0.5) has bounds from x = 0.84, but its near edge is the line
    x + y = 2.05, 0.035 beyond the first cube's edge at (1, 1); moved by 1.45 that line cuts it.
    Both keep faces coplanar with the first cube's at z = 0 and 1."""
    write_obj(tmp_path / "cube.obj")
    d = glass_scene(tmp_path)
    d["shapes"] = [cube(name="one", material="glass"), dict(second, name="two")]
    if how is None:
        parse_scene(d, tmp_path / "scene.toml")
    else:
        err = error_of(d, tmp_path / "scene.toml")
        assert str(err) == f'{tmp_path / "scene.toml"}: shapes[1]: mesh "two" {how} shapes[0] (mesh "one"){SUFFIX}'


def test_triangles_meet_exactly():
    """The triangle-triangle test on cases whose answer is known: crossing, touching at a vertex
    or along an edge, coplanar overlapping / touching / apart, and apart in parallel planes."""
    from glasspt.scene.overlaps import triangles_meet

    t = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    cases = [
        (np.array([[0.2, 0.2, -1], [0.2, 0.2, 1], [0.3, 0.3, 1]]), True),  # pierces t
        (np.array([[0.5, 0.5, 0], [0.5, 0.5, 1], [1, 1, 1]]), True),  # a vertex on t's long edge
        (np.array([[1, 0, 0], [2, 0, 1], [2, 1, 1]]), True),  # shares t's corner (1, 0, 0)
        (np.array([[0.6, 0.6, -1], [0.6, 0.6, 1], [1, 1, 1]]), False),  # passes beyond the long edge
        (np.array([[0.1, 0.1, 0], [2, 0.1, 0], [0.1, 2, 0]]), True),  # coplanar, overlapping
        (np.array([[0.1, 0.1, 0], [0.2, 0.1, 0], [0.1, 0.2, 0]]), True),  # coplanar, inside t
        (np.array([[0.5, 0.5, 0], [1, 1, 0], [0, 2, 0]]), True),  # coplanar, touching at a point
        (np.array([[0.6, 0.6, 0], [1, 1, 0], [0.6, 2, 0]]), False),  # coplanar, apart
        (np.array([[0, 0, 1e-9], [1, 0, 1e-9], [0, 1, 1e-9]]), False),  # parallel plane
    ]
    q = np.stack([c for c, _ in cases])
    p = np.broadcast_to(t, q.shape)
    expected = np.array([m for _, m in cases])
    np.testing.assert_array_equal(triangles_meet(p, q), expected)
    np.testing.assert_array_equal(triangles_meet(q, p), expected)


def test_overlap_check_of_the_bunny_is_fast(bunny_scene):
    """The bundled bunny (69k triangles) against a glass sphere crossing it, a sphere inside it,
    and a copy of itself shifted by a fraction of its size: errors, each within a second."""
    import time

    from glasspt.scene.overlaps import Solid, pair_relation

    t = bunny_scene.triangles
    tri = t.vertices[t.material == bunny_scene.materials.index("bunny")].astype(np.float64)
    lo, hi = tri.reshape(-1, 3).min(0), tri.reshape(-1, 3).max(0)
    bunny = Solid(0, "mesh", triangles=tri)
    depth = hi[2] - lo[2]
    cases = [(Solid(1, "sphere", center=0.5 * (lo + hi) + [0, 0, depth], radius=0.6 * depth), "overlaps"),
             (Solid(1, "mesh", triangles=tri + 0.05 * (hi - lo)), "overlaps"),
             (Solid(1, "sphere", center=np.array([0.10, 0.6, -0.35]), radius=0.05), "is inside")]  # 0.2 deep
    for other, how in cases:
        start = time.perf_counter()
        assert pair_relation(bunny, other) == how
        assert time.perf_counter() - start < 1.0


def test_per_material_models():
    """A material's own ndf / fresnel override the render's; the renderer gets one model name
    when every material shares it and the per-material tuple otherwise."""
    s = parse_scene(base(), FILE)
    assert s.materials.ndf == ["phong", "phong"] and s.materials.models("ndf", "phong") == "phong"
    d = with_("materials.white.ndf", "ggx", with_("materials.white.fresnel", "none",
                                                   with_("materials.glass.fresnel", "exact")))
    s = parse_scene(d, FILE)
    assert s.materials.ndf == ["ggx", "phong"] and s.materials.fresnel == ["none", "exact"]
    assert s.materials.models("ndf", "phong") == ("ggx", "phong")
    expect(with_("materials.glass.fresnel", "none"), "materials.glass.fresnel", "opaque materials")
    expect(with_("materials.white.fresnel", "exact"), "materials.white.fresnel", "needs a dielectric")
    expect(with_("materials.white.ndf", "cook"), "materials.white.ndf", "ggx")
    env = parse_scene(with_("environment", {"radiance": 1.0}, d), FILE)
    assert len(env.materials.ndf) == len(env.materials.names) == 3
