"""Reading and validating TOML scene files into :class:`~glasspt.scene.types.Scene`.

File format (every key listed; any other key, anywhere, is an error)::

    [film]                       # required (unless [camera] gives width and height)
    width = 256                  # positive integers (pixels)
    height = 256

    [camera]                     # required: a look-at camera ...
    eye = [0, 1, 3.4]            # position, scene units
    target = [0, 1, 0]           # a point looked at (not equal to eye)
    up = [0, 1, 0]               # optional, default [0, 1, 0]; not parallel to target - eye
    fov = 40.0                   # full vertical field of view, degrees, in (0, 180)

    [camera]                     # ... or a calibrated one (OpenCV's conventions; no look-at key)
    fx = 500.0                   # focal lengths in pixels, > 0
    fy = 500.0
    cx = 319.5                   # principal point in pixels: (0, 0) is the centre of the
    cy = 239.5                   # top-left pixel, x right, y down
    matrix = [[1, 0, 0, 0], [0, -1, 0, 1], [0, 0, -1, 3.4], [0, 0, 0, 1]]
                                 # camera-to-world, 4 rows of 4: columns the camera's x (right),
                                 # y (down), z (forward) in world coordinates and its centre;
                                 # the 3x3 a rotation (within 1e-4, then made exact), last row
                                 # 0 0 0 1; or instead OpenCV's world-to-camera pose:
    # R = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]   # 3 rows of 3, a rotation: X_cam = R X_world + t
    # t = [0, 1, 3.4]
    dist = [-0.3, 0.1, 0.001, 0.001]  # optional Brown-Conrady [k1, k2, p1, p2] or [k1, k2, p1,
                                 # p2, k3] (OpenCV's order); it must be invertible over the image
    width = 640                  # optional: the calibration's image size (both or neither); the
    height = 480                 # film's size when [film] is absent, else it must equal it

A calibrated camera's intrinsics are in pixels of its image (``width`` x ``height``, or the
film's when not given); rendering at another size (``--width``/``--height``) rescales them (see
:mod:`glasspt.scene.camera` and ``docs/camera.md``).

    [render]                     # optional, as is every key in it (defaults: RenderSettings)
    spp = 16                     # samples per pixel, >= 1
    max_depth = 8                # >= 1
    seed = 0                     # 0 <= seed < 2**32
    mis = "power"                # "power" | "balance" | "nee" | "bsdf"
    rr_depth = 3                 # >= 0
    ndf = "phong"                # "phong" | "beckmann" | "ggx"
    fresnel = "schlick"          # "schlick" | "exact"
    mesh_backend = "auto"        # "auto" | "brute" | "embree" | "bvh"
    light_select = "power"       # "power" | "uniform": how a light sample picks its light
    side_normal = "shading"      # "shading" | "geometric": the normal that decides a surface's side

    [environment]                # optional: a light at infinity (see glasspt.lights.environment)
    file = "sky.exr"             # equirectangular EXR (width = 2 x height), texels >= 0, finite
    radiance = [r, g, b]         # instead of file: a constant sky of this radiance
    scale = 1.0                  # radiance scale (colour >= 0), the material row "environment"
    rotate = [rx, ry, rz]        # degrees, X then Y then Z: d_world = R d_map

    [materials.NAME]             # every key optional
    Kd = [r, g, b]               # diffuse albedo, each channel in [0, 1], default 0
    Ks = [r, g, b]               # specular albedo, in [0, 1], default 0
    alpha = 50.0                 # Phong exponent of the NDF, >= 0, default 1
    Kt = [r, g, b]               # transmittance per scene unit of path inside, [0, 1], default 0
    ior = 1.5                    # index of refraction, > 0, default 1
    emission = [r, g, b]         # emitted radiance, >= 0 (unbounded), default 0
    ndf = "ggx"                  # this material's NDF, default [render] ndf
    fresnel = "schlick"          # default [render] fresnel; "schlick" | "exact" for a dielectric
                                 # (Kt > 0), "schlick" (F0 = Ks) | "none" (F = Ks) when opaque
    # a colour may also be one number, meaning grey: Kd = 0.5

    [[shapes]]                   # at least one; each may have name = "..." (informational)
    type = "sphere"              # center = [x, y, z], radius > 0
    type = "quad"                # corner, edge1, edge2: normal = edge1 x edge2 (non-degenerate)
    type = "box"                 # min, max (max > min per axis), optional rotate = [rx, ry, rz]
                                 # degrees about the box centre; becomes 6 outward quads
    type = "mesh"                # file (relative to the scene file's folder), optional
                                 # scale = s or [sx, sy, sz] (non-zero), rotate = [rx, ry, rz]
                                 # degrees (X then Y then Z, about the origin, after scale),
                                 # translate = [x, y, z], or instead matrix = 4 rows of 4
                                 # (affine: p_world = M p), normals = "vertex" | "face",
                                 # close_holes = true (default; false: an open opaque surface)
    type = "gltf"                # file (.gltf / .glb): its meshes with their own materials
                                 # (no material key), see glasspt.scene.gltf; its camera and
                                 # film aspect and ndf = "ggx" are the defaults where the TOML
                                 # gives none; approximate = true maps what glasspt lacks
    material = "NAME"            # every shape but gltf: a name from [materials]

Dielectric shapes (a material with some Kt channel > 0: spheres, boxes, meshes) must not
overlap, touch or lie one inside another: glasspt has no stack of media, so each is rendered as
its own medium in air, and a pair that meets or nests is an error naming both
(:mod:`glasspt.scene.overlaps`).

Numbers: integers are accepted where floats are expected, booleans never; NaN and Inf are
errors. Vectors have exactly 3 components. Every problem raises
:class:`~glasspt.errors.SceneError` naming the file and the dotted field, e.g.
``shapes[2].radius`` or ``materials.glass.ior``.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from glasspt.errors import ImageError, SceneError
from glasspt.io.exr import read_exr_rgb

from ..core.fields import MATERIAL_FIELDS, MATERIAL_TABLE, MaterialField
from .camera import undistortion_failure
from .gltf import GLTF_SUFFIXES, GltfContent, read_gltf
from .meshes import PlacedMesh, load_mesh, rotation_matrix
from .mitsuba_xml import read_mitsuba_xml
from .overlaps import Solid, find_overlap
from .types import (
    ENVIRONMENT_MATERIAL,
    FRESNELS,
    LIGHT_SELECTIONS,
    MATERIAL_FRESNELS,
    MATERIAL_MODELS,
    MESH_BACKENDS,
    MIS_MODES,
    NDFS,
    SIDE_NORMALS,
    Camera,
    Environment,
    Film,
    Materials,
    MeshInfo,
    Quads,
    RenderSettings,
    Scene,
    Spheres,
    Triangles,
)

__all__ = ["load_scene", "parse_scene"]

_TOP_KEYS = ("film", "camera", "render", "environment", "materials", "shapes")
_FILM_KEYS = ("width", "height")
_LOOKAT_KEYS = ("eye", "target", "up", "fov")
_CALIBRATED_KEYS = ("fx", "fy", "cx", "cy", "matrix", "R", "t", "dist", "width", "height")
_ROTATION_TOL = 1e-4  # max |R R^T - I| of a calibrated camera's rotation (then made exact by SVD)
_RENDER_KEYS = ("spp", "max_depth", "seed", "mis", "rr_depth", "ndf", "fresnel", "mesh_backend",
                "light_select", "side_normal")
_ENVIRONMENT_KEYS = ("file", "radiance", "scale", "rotate")
_CONSTANT_SKY_SHAPE = (8, 16)  # texels of a constant-colour sky: fine enough that sampling by
# luminance x solid angle is uniform over the sphere
_SHAPE_KEYS = {
    "sphere": ("center", "radius"),
    "quad": ("corner", "edge1", "edge2"),
    "box": ("min", "max", "rotate"),
    "mesh": ("file", "scale", "rotate", "translate", "matrix", "normals", "close_holes"),
    "gltf": ("file", "approximate"),
}
_SHAPE_COMMON = ("type", "material", "name")
_GLTF_FILM_HEIGHT = 256  # film height of a glTF scene whose TOML gives no [film] (width from the camera's aspect)
_REQUIRED = {
    "sphere": ("center", "radius"),
    "quad": ("corner", "edge1", "edge2"),
    "box": ("min", "max"),
    "mesh": ("file",),
    "gltf": ("file",),
}
_FLOAT32_MAX = float(np.finfo(np.float32).max)
_PARALLEL_EPS = 1e-6  # |a x b| <= eps |a| |b| counts as parallel / degenerate


def _describe(value: Any) -> str:
    """A short description of a TOML value for error messages."""
    if isinstance(value, bool):
        return f"boolean {str(value).lower()}"
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return f"an array of length {len(value)}"
    if isinstance(value, (int, float)):
        return repr(value)
    return type(value).__name__


class _Checker:
    """Validation helpers that raise :class:`SceneError` for one scene file."""

    def __init__(self, file: str):
        self.file = file

    def fail(self, field: str, message: str) -> SceneError:
        return SceneError(self.file, field, message)

    # --- containers -------------------------------------------------------------------------

    def table(self, value: Any, field: str, allowed: tuple[str, ...]) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(field, f"must be a table (got {_describe(value)})")
        for key in value:
            if key not in allowed:
                where = f"{field}.{key}" if field else key
                raise self.fail(where, f"unknown key (expected one of: {', '.join(allowed)})")
        return value

    def require(self, table: dict[str, Any], field: str, keys: tuple[str, ...]) -> None:
        for key in keys:
            if key not in table:
                where = f"{field}.{key}" if field else key
                raise self.fail(where, "missing (required)")

    # --- scalars ----------------------------------------------------------------------------

    def number(self, value: Any, field: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(field, f"must be a number (got {_describe(value)})")
        x = float(value) if not isinstance(value, int) or abs(value) < 2**1023 else math.inf
        if not math.isfinite(x):
            raise self.fail(field, f"must be finite (got {value!r})")
        if abs(x) > _FLOAT32_MAX:
            raise self.fail(field, f"is too large for float32 (got {x:g})")
        return x

    def real(
        self,
        value: Any,
        field: str,
        *,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> float:
        x = self.number(value, field)
        if gt is not None and not x > gt:
            raise self.fail(field, f"must be > {gt:g} (got {x:g})")
        if ge is not None and not x >= ge:
            raise self.fail(field, f"must be >= {ge:g} (got {x:g})")
        if lt is not None and not x < lt:
            raise self.fail(field, f"must be < {lt:g} (got {x:g})")
        if le is not None and not x <= le:
            raise self.fail(field, f"must be <= {le:g} (got {x:g})")
        return x

    def integer(self, value: Any, field: str, *, ge: int | None = None, lt: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(field, f"must be an integer (got {_describe(value)})")
        if ge is not None and value < ge:
            raise self.fail(field, f"must be >= {ge} (got {value})")
        if lt is not None and value >= lt:
            raise self.fail(field, f"must be < {lt} (got {value})")
        return int(value)

    def string(self, value: Any, field: str) -> str:
        if not isinstance(value, str):
            raise self.fail(field, f"must be a string (got {_describe(value)})")
        return value

    def choice(self, value: Any, field: str, options: tuple[str, ...]) -> str:
        s = self.string(value, field)
        if s not in options:
            opts = ", ".join(f'"{o}"' for o in options)
            raise self.fail(field, f"must be one of {opts} (got {s!r})")
        return s

    # --- vectors ----------------------------------------------------------------------------

    def vec3(self, value: Any, field: str) -> np.ndarray:
        if not isinstance(value, list):
            raise self.fail(field, f"must be an array of 3 numbers (got {_describe(value)})")
        if len(value) != 3:
            raise self.fail(field, f"must have 3 components (got {len(value)})")
        return np.array([self.number(x, f"{field}[{i}]") for i, x in enumerate(value)], dtype=np.float64)

    def colour(self, value: Any, field: str, *, upper: float | None, lower: float = 0.0) -> np.ndarray:
        """A colour: 3 numbers, or one number meaning grey; each in [lower, upper] (no upper if None)."""
        if isinstance(value, list):
            c = self.vec3(value, field)
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            c = np.full(3, self.number(value, field))
        else:
            raise self.fail(field, f"must be a colour: a number or an array of 3 numbers (got {_describe(value)})")
        rng = f"[{lower:g}, {upper:g}]" if upper is not None else f">= {lower:g}"
        for i, x in enumerate(c):
            if x < lower or (upper is not None and x > upper):
                where = f"{field}[{i}]" if isinstance(value, list) else field
                raise self.fail(where, f"must be in {rng} (got {x:g})")
        return c

    def nonzero_vec(self, value: Any, field: str) -> np.ndarray:
        v = self.vec3(value, field)
        if not np.any(v != 0):
            raise self.fail(field, "must not be the zero vector")
        return v


def _parallel(a: np.ndarray, b: np.ndarray) -> bool:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return True
    return bool(np.linalg.norm(np.cross(a, b)) <= _PARALLEL_EPS * na * nb)


# --------------------------------------------------------------------------------------------
# sections


def _parse_film(ck: _Checker, data: dict[str, Any]) -> Film:
    if "film" not in data:
        size = _calibration_size(ck, data)
        if size is not None:  # a calibrated camera's image size is the film's
            return Film(width=size[0], height=size[1])
        raise ck.fail("film", "missing (required table with width and height)")
    t = ck.table(data["film"], "film", _FILM_KEYS)
    ck.require(t, "film", _FILM_KEYS)
    return Film(
        width=ck.integer(t["width"], "film.width", ge=1),
        height=ck.integer(t["height"], "film.height", ge=1),
    )


def _calibration_size(ck: _Checker, data: dict[str, Any]) -> tuple[int, int] | None:
    """The ``[camera]`` table's ``width`` and ``height`` (both or neither), or None."""
    t = data.get("camera")
    if not isinstance(t, dict) or ("width" not in t and "height" not in t):
        return None
    ck.require(t, "camera", ("width", "height"))
    return ck.integer(t["width"], "camera.width", ge=1), ck.integer(t["height"], "camera.height", ge=1)


def _parse_camera(ck: _Checker, data: dict[str, Any], film: Film) -> Camera:
    if "camera" not in data:
        raise ck.fail("camera", "missing (required table with eye, target, fov, or fx, fy, cx, cy and a pose)")
    t = ck.table(data["camera"], "camera", _LOOKAT_KEYS + _CALIBRATED_KEYS)
    calibrated = [k for k in _CALIBRATED_KEYS if k in t]
    look_at = [k for k in _LOOKAT_KEYS if k in t]
    if calibrated and look_at:
        keys = ", ".join(look_at)
        raise ck.fail(f"camera.{calibrated[0]}", f"a calibrated camera's key, mixed with the look-at key(s) {keys}: "
                      "give either eye, target, up, fov or fx, fy, cx, cy and a pose")
    if calibrated:
        return _parse_calibrated_camera(ck, t, film)
    ck.require(t, "camera", ("eye", "target", "fov"))
    eye = ck.vec3(t["eye"], "camera.eye")
    target = ck.vec3(t["target"], "camera.target")
    up = ck.nonzero_vec(t["up"], "camera.up") if "up" in t else np.array([0.0, 1.0, 0.0])
    fov = ck.real(t["fov"], "camera.fov", gt=0.0, lt=180.0)
    view = target - eye
    if not np.any(view != 0):
        raise ck.fail("camera.target", "must differ from camera.eye")
    if _parallel(up, view):
        raise ck.fail("camera.up", "must not be parallel to target - eye")
    if not np.all(np.isfinite(view)):
        raise ck.fail("camera.target", "target - eye overflows")
    return Camera(
        eye=eye.astype(np.float32),
        target=target.astype(np.float32),
        up=up.astype(np.float32),
        fov=float(fov),
    )


def _rows(ck: _Checker, value: Any, field: str, n: int) -> np.ndarray:
    """``n`` rows of ``n`` numbers, float64."""
    if not (isinstance(value, list) and len(value) == n and all(isinstance(r, list) and len(r) == n for r in value)):
        raise ck.fail(field, f"must be {n} rows of {n} numbers (got {_describe(value)})")
    return np.array([[ck.number(x, f"{field}[{i}][{j}]") for j, x in enumerate(r)] for i, r in enumerate(value)])


def _short(x: float) -> str:
    """``x`` to one significant digit, exponent unpadded: 3e-2."""
    return f"{x:.0e}".replace("e-0", "e-").replace("e+0", "e+")


def _rotation(ck: _Checker, r: np.ndarray, field: str, what: str) -> np.ndarray:
    """``r`` checked to be a rotation within :data:`_ROTATION_TOL`, returned as the nearest one."""
    off = float(np.max(np.abs(r @ r.T - np.eye(3))))
    if not off <= _ROTATION_TOL:
        raise ck.fail(field, f"{what}not a rotation (R R^T differs from I by {_short(off)})")
    if not np.linalg.det(r) > 0:
        raise ck.fail(field, f"{what}not a rotation (det R = {np.linalg.det(r):.3g}: a reflection)")
    if off <= 1e-12:  # a rotation to float64 rounding: kept as given (a written pose reads back exactly)
        return r
    u, _, vt = np.linalg.svd(r)
    return u @ vt


def _parse_calibrated_camera(ck: _Checker, t: dict[str, Any], film: Film) -> Camera:
    """A ``[camera]`` of intrinsics, pose and distortion (OpenCV's conventions; module doc)."""
    ck.require(t, "camera", ("fx", "fy", "cx", "cy"))
    fx = ck.real(t["fx"], "camera.fx", gt=0.0)
    fy = ck.real(t["fy"], "camera.fy", gt=0.0)
    cx = ck.number(t["cx"], "camera.cx")
    cy = ck.number(t["cy"], "camera.cy")
    if "matrix" in t:
        for key in ("R", "t"):
            if key in t:
                raise ck.fail(f"camera.{key}", "give either matrix (camera-to-world) or R and t (world-to-camera)")
        m = _rows(ck, t["matrix"], "camera.matrix", 4)
        if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
            got = ", ".join(f"{x:g}" for x in m[3])
            raise ck.fail("camera.matrix", f"the last row must be [0, 0, 0, 1] (got [{got}])")
        rot = _rotation(ck, m[:3, :3], "camera.matrix", "its upper-left 3x3 is ")
        centre = m[:3, 3]
    elif "R" in t or "t" in t:
        ck.require(t, "camera", ("R", "t"))
        rot_w2c = _rotation(ck, _rows(ck, t["R"], "camera.R", 3), "camera.R", "")
        tvec = ck.vec3(t["t"], "camera.t")
        rot, centre = rot_w2c.T, -rot_w2c.T @ tvec
    else:
        raise ck.fail("camera.matrix", "missing: a calibrated camera needs a pose, matrix (camera-to-world) "
                      "or R and t (world-to-camera)")
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, centre
    if not np.all(np.isfinite(pose)):
        raise ck.fail("camera.t" if "t" in t else "camera.matrix", "the camera's centre overflows")
    dist = np.zeros(5)
    if "dist" in t:
        value = t["dist"]
        if not isinstance(value, list):
            raise ck.fail("camera.dist", "must be an array [k1, k2, p1, p2] or [k1, k2, p1, p2, k3] "
                          f"(got {_describe(value)})")
        if len(value) not in (4, 5):
            raise ck.fail("camera.dist", f"must have 4 or 5 components, [k1, k2, p1, p2(, k3)] (got {len(value)})")
        dist[: len(value)] = [ck.number(x, f"camera.dist[{i}]") for i, x in enumerate(value)]
    size = _calibration_size(ck, {"camera": t})
    if size is not None:
        for key, own, theirs in (("width", size[0], film.width), ("height", size[1], film.height)):
            if own != theirs:
                raise ck.fail(f"camera.{key}", f"the calibration's image {key} must equal film.{key} "
                              f"(got {own}, film {theirs}); leave [film] out to render at the camera's size")
    width, height = size if size is not None else (film.width, film.height)
    failure = undistortion_failure(fx, fy, cx, cy, dist, width, height)
    if failure is not None:
        raise ck.fail("camera.dist", failure)
    return Camera(fx=fx, fy=fy, cx=cx, cy=cy, pose=pose, dist=dist, width=width, height=height)


def _parse_render(ck: _Checker, data: dict[str, Any]) -> RenderSettings:
    if "render" not in data:
        return RenderSettings()
    t = ck.table(data["render"], "render", _RENDER_KEYS)
    kw: dict[str, Any] = {}
    if "spp" in t:
        kw["spp"] = ck.integer(t["spp"], "render.spp", ge=1)
    if "max_depth" in t:
        kw["max_depth"] = ck.integer(t["max_depth"], "render.max_depth", ge=1)
    if "seed" in t:
        kw["seed"] = ck.integer(t["seed"], "render.seed", ge=0, lt=2**32)
    if "rr_depth" in t:
        kw["rr_depth"] = ck.integer(t["rr_depth"], "render.rr_depth", ge=0)
    for key, options in (("mis", MIS_MODES), ("ndf", NDFS), ("fresnel", FRESNELS), ("mesh_backend", MESH_BACKENDS),
                         ("light_select", LIGHT_SELECTIONS), ("side_normal", SIDE_NORMALS)):
        if key in t:
            kw[key] = ck.choice(t[key], f"render.{key}", options)
    return RenderSettings(**kw)


def _material_value(ck: _Checker, spec: MaterialField, value: Any, field: str) -> np.ndarray | float:
    """One field of a material (``spec``, a row of MATERIAL_TABLE), checked against its
    scene-file range: a colour is 3 numbers or one (grey), a scalar one number."""
    r = spec.file_range
    upper = None if math.isinf(r.hi) else r.hi
    if not spec.colour:
        gt, ge = (r.lo, None) if r.open_lo else (None, r.lo)
        return ck.real(value, field, gt=gt, ge=ge, le=upper)
    if r.open_lo:  # pragma: no cover - MATERIAL_TABLE has no colour with an open lower end
        raise AssertionError(f"{spec.name}: Checker.colour checks a closed lower end")
    return ck.colour(value, field, lower=r.lo, upper=upper)


def _parse_materials(ck: _Checker, data: dict[str, Any], settings: RenderSettings) -> Materials:
    raw = data.get("materials", {})
    if not isinstance(raw, dict):
        raise ck.fail("materials", f"must be a table of materials (got {_describe(raw)})")
    rows: dict[str, dict[str, Any]] = {}
    for name, value in raw.items():
        field = f"materials.{name}"
        if not name:
            raise ck.fail(field, "material name must not be empty")
        t = ck.table(value, field, MATERIAL_FIELDS + MATERIAL_MODELS)
        row: dict[str, Any] = {}
        for spec in MATERIAL_TABLE:
            row[spec.name] = _material_value(ck, spec, t.get(spec.name, spec.default), f"{field}.{spec.name}")
        dielectric = bool(np.max(row["Kt"]) > 0)
        row["ndf"] = ck.choice(t["ndf"], f"{field}.ndf", NDFS) if "ndf" in t else settings.ndf
        row["fresnel"] = settings.fresnel
        if "fresnel" in t:
            row["fresnel"] = ck.choice(t["fresnel"], f"{field}.fresnel", MATERIAL_FRESNELS)
            if dielectric and row["fresnel"] == "none":
                raise ck.fail(f"{field}.fresnel", "none is for opaque materials (this one has Kt > 0): "
                              "a dielectric's Fresnel term is schlick or exact")
            if not dielectric and row["fresnel"] == "exact":
                raise ck.fail(f"{field}.fresnel", "exact needs a dielectric (Kt > 0); an opaque material's "
                              "specular is schlick (F0 = Ks) or none (F = Ks)")
        rows[name] = row
    names = list(rows)

    def array(spec: MaterialField) -> np.ndarray:
        return np.array([rows[n][spec.name] for n in names], dtype=np.float32).reshape((len(names),) + spec.shape)

    return Materials(
        names=names,
        **{spec.name: array(spec) for spec in MATERIAL_TABLE},
        ndf=[rows[n]["ndf"] for n in names],
        fresnel=[rows[n]["fresnel"] for n in names],
    )


def _read_environment_map(ck: _Checker, fname: str, base: Path) -> np.ndarray:
    """The (H, 2H, 3) texels of an environment EXR, checked: equirectangular, finite, >= 0,
    some light."""
    field = "environment.file"
    path = Path(fname)
    if not path.is_absolute():
        path = base / path
    try:
        tex = read_exr_rgb(path)
    except ImageError as e:
        raise ck.fail(field, f"{path}: {e.message}") from None
    h, w = tex.shape[:2]
    if w != 2 * h:
        raise ck.fail(field, f"{path}: not an equirectangular map: {w}x{h} pixels, width must be 2 x height")
    negative = int(np.count_nonzero(tex < 0))
    if negative:
        raise ck.fail(field, f"{path}: {negative} negative texel values (radiance must be >= 0)")
    if not np.any(tex > 0):
        raise ck.fail(field, f"{path}: the map is black everywhere (it would emit nothing)")
    return tex.astype(np.float32)


def _parse_environment(ck: _Checker, data: dict[str, Any], materials: Materials,
                       base: Path, settings: RenderSettings) -> tuple[Environment | None, Materials]:
    """The [environment] table, and the material table with its scale appended as the row
    named ENVIRONMENT_MATERIAL (the differentiable radiance scale)."""
    if "environment" not in data:
        return None, materials
    t = ck.table(data["environment"], "environment", _ENVIRONMENT_KEYS)
    if ("file" in t) == ("radiance" in t):
        raise ck.fail("environment", "needs exactly one of file (an equirectangular EXR) or radiance (a colour)")
    if ENVIRONMENT_MATERIAL in materials.names:
        raise ck.fail(f"materials.{ENVIRONMENT_MATERIAL}",
                      "this name is reserved for the [environment] table's radiance scale")
    scale = ck.colour(t["scale"], "environment.scale", upper=None) if "scale" in t else np.ones(3)
    rotate = ck.vec3(t["rotate"], "environment.rotate") if "rotate" in t else np.zeros(3)
    if "file" in t:
        fname = ck.string(t["file"], "environment.file")
        if not fname:
            raise ck.fail("environment.file", "must not be empty")
        texture = _read_environment_map(ck, fname, base)
        emission = scale
    else:
        radiance = ck.colour(t["radiance"], "environment.radiance", upper=None)
        if not np.any(radiance > 0) or not np.any(scale > 0):
            raise ck.fail("environment.radiance", "a constant sky must emit (some channel of radiance x scale > 0)")
        texture = np.ones(_CONSTANT_SKY_SHAPE + (3,), np.float32)
        emission = radiance * scale
    if not np.all(np.isfinite(emission.astype(np.float32))):
        raise ck.fail("environment.scale", "radiance x scale overflows float32")
    # the scale's row: every field its scene-file default but emission
    m = materials
    values: dict[str, Any] = {spec.name: spec.default for spec in MATERIAL_TABLE} | {"emission": emission}

    def grow(a: np.ndarray, row: Any) -> np.ndarray:
        return np.concatenate([a, np.broadcast_to(np.asarray(row, np.float32), (1,) + a.shape[1:])])

    materials = Materials(
        names=m.names + [ENVIRONMENT_MATERIAL],
        **{spec.name: grow(getattr(m, spec.name), values[spec.name]) for spec in MATERIAL_TABLE},
        ndf=m.ndf + [settings.ndf], fresnel=m.fresnel + [settings.fresnel],
    )
    env = Environment(texture=texture, rotate=rotate.astype(np.float32), material=len(m.names),
                      file=str(t["file"]) if "file" in t else None)
    return env, materials


def _box_quads(lo: np.ndarray, hi: np.ndarray, rotate: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The 6 faces of a box as (corner, edge1, edge2), ``edge1 x edge2`` pointing out of the box.

    The box ``[lo, hi]`` is rotated by ``rotate`` (degrees, X then Y then Z) about its centre.
    """
    c = 0.5 * (lo + hi)
    h = 0.5 * (hi - lo)
    ex, ey, ez = np.diag(2.0 * h)
    m = -h  # local min corner
    local = [
        (np.array([h[0], -h[1], -h[2]]), ey, ez),  # +x: y x z = +x
        (m, ez, ey),  # -x: z x y = -x
        (np.array([-h[0], h[1], -h[2]]), ez, ex),  # +y: z x x = +y
        (m, ex, ez),  # -y: x x z = -y
        (np.array([-h[0], -h[1], h[2]]), ex, ey),  # +z: x x y = +z
        (m, ey, ex),  # -z: y x x = -z
    ]
    r = rotation_matrix(rotate)
    return [(r @ p + c, r @ e1, r @ e2) for p, e1, e2 in local]


class _ShapeLists:
    """The shapes of a scene as they are parsed, one list per array of Spheres, Quads and
    Triangles, and the dielectric solids that the overlap check needs."""

    def __init__(self) -> None:
        self.sph_c: list[np.ndarray] = []
        self.sph_r: list[float] = []
        self.sph_m: list[int] = []
        self.quads: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []
        self.tris: list[tuple[np.ndarray, np.ndarray, int, bool]] = []
        self.infos: list[MeshInfo] = []
        self.solids: list[Solid] = []

    def add_mesh(self, placed: PlacedMesh, mat: int) -> None:
        self.tris.append((placed.vertices, placed.normals, mat, placed.smooth))
        self.infos.append(placed.info)

    def arrays(self, ck: _Checker) -> tuple[Spheres, Quads, Triangles]:
        def vecs(rows: list[np.ndarray]) -> np.ndarray:
            return np.array(rows, dtype=np.float32).reshape(len(rows), 3)

        spheres = Spheres(center=vecs(self.sph_c), radius=np.array(self.sph_r, dtype=np.float32).reshape(-1),
                          material=np.array(self.sph_m, dtype=np.int32).reshape(-1))
        quads = Quads(corner=vecs([q[0] for q in self.quads]), edge1=vecs([q[1] for q in self.quads]),
                      edge2=vecs([q[2] for q in self.quads]),
                      material=np.array([q[3] for q in self.quads], dtype=np.int32).reshape(-1))
        if self.tris:
            triangles = Triangles(
                vertices=np.concatenate([v for v, _, _, _ in self.tris]).astype(np.float32),
                normals=np.concatenate([n for _, n, _, _ in self.tris]).astype(np.float32),
                material=np.concatenate([np.full(len(v), m, np.int32) for v, _, m, _ in self.tris]),
                smooth=np.concatenate([np.full(len(v), sm, bool) for v, _, _, sm in self.tris]),
            )
        else:
            triangles = Triangles(vertices=np.zeros((0, 3, 3), np.float32), normals=np.zeros((0, 3, 3), np.float32),
                                  material=np.zeros((0,), np.int32), smooth=np.zeros((0,), bool))
        for name, arr in (("center", spheres.center), ("radius", spheres.radius), ("corner", quads.corner),
                          ("edge1", quads.edge1), ("edge2", quads.edge2)):
            if not np.all(np.isfinite(arr)):
                raise ck.fail("shapes", f"a {name} overflows float32")
        return spheres, quads, triangles


def _parse_shapes(ck: _Checker, data: dict[str, Any], materials: Materials, base: Path,
                  gltfs: dict[int, GltfContent]) -> tuple[Spheres, Quads, Triangles, list[MeshInfo]]:
    if "shapes" not in data:
        raise ck.fail("shapes", "missing: a scene needs at least one [[shapes]] entry")
    shapes = data["shapes"]
    if not isinstance(shapes, list):
        raise ck.fail("shapes", f"must be an array of tables ([[shapes]]) (got {_describe(shapes)})")
    if not shapes:
        raise ck.fail("shapes", "a scene needs at least one shape")
    out = _ShapeLists()
    for i, shape in enumerate(shapes):
        field = f"shapes[{i}]"
        if not isinstance(shape, dict):
            raise ck.fail(field, f"must be a table (got {_describe(shape)})")
        if "type" not in shape:
            raise ck.fail(f"{field}.type", f"missing (one of: {', '.join(_SHAPE_KEYS)})")
        kind = ck.choice(shape["type"], f"{field}.type", tuple(_SHAPE_KEYS))
        if kind == "gltf":  # its meshes carry their own materials
            for content_mesh in gltfs[i].meshes:
                mat = materials.index(content_mesh.material)
                out.add_mesh(content_mesh.placed, mat)
                if np.max(materials.Kt[mat]) > 0:
                    out.solids.append(Solid(i, "mesh", content_mesh.label,
                                            triangles=_as_float32(content_mesh.placed.vertices)))
            continue
        t = ck.table(shape, field, _SHAPE_COMMON + _SHAPE_KEYS[kind])
        ck.require(t, field, _REQUIRED[kind] + ("material",))
        if "name" in t:
            ck.string(t["name"], f"{field}.name")
        mname = ck.string(t["material"], f"{field}.material")
        if mname not in materials.names:
            known = ", ".join(materials.names) if materials.names else "none defined"
            raise ck.fail(f"{field}.material", f"unknown material {mname!r} (known: {known})")
        mat = materials.index(mname)
        solid = _SHAPE_PARSERS[kind](ck, t, field, mat, out, materials, base)
        if solid is not None and np.max(materials.Kt[mat]) > 0:
            out.solids.append(Solid(i, kind, t.get("name"), **solid))
    spheres, quads, triangles = out.arrays(ck)
    _check_overlaps(ck, out.solids)
    return spheres, quads, triangles, out.infos


def _sphere(ck: _Checker, t: dict, field: str, mat: int, out: _ShapeLists, materials: Materials,
            base: Path) -> dict[str, Any]:
    center = ck.vec3(t["center"], f"{field}.center")
    radius = ck.real(t["radius"], f"{field}.radius", gt=0.0)
    out.sph_c.append(center)
    out.sph_r.append(radius)
    out.sph_m.append(mat)
    return {"center": _as_float32(center), "radius": float(_as_float32(radius))}


def _quad(ck: _Checker, t: dict, field: str, mat: int, out: _ShapeLists, materials: Materials,
          base: Path) -> None:
    corner = ck.vec3(t["corner"], f"{field}.corner")
    e1 = ck.vec3(t["edge1"], f"{field}.edge1")
    e2 = ck.vec3(t["edge2"], f"{field}.edge2")
    if _parallel(e1, e2):
        raise ck.fail(f"{field}.edge2", "edge1 and edge2 are zero or parallel: the quad is degenerate")
    out.quads.append((corner, e1, e2, mat))


def _box(ck: _Checker, t: dict, field: str, mat: int, out: _ShapeLists, materials: Materials,
         base: Path) -> dict[str, Any]:
    lo = ck.vec3(t["min"], f"{field}.min")
    hi = ck.vec3(t["max"], f"{field}.max")
    for axis in range(3):
        if not hi[axis] > lo[axis]:
            raise ck.fail(f"{field}.max", f"must exceed min on every axis "
                          f"(axis {'xyz'[axis]}: {hi[axis]:g} <= {lo[axis]:g})")
    rot = ck.vec3(t["rotate"], f"{field}.rotate") if "rotate" in t else np.zeros(3)
    faces = _box_quads(lo, hi, rot)
    out.quads.extend((corner, e1, e2, mat) for corner, e1, e2 in faces)
    return {"triangles": _quad_triangles(faces)}


def _mesh(ck: _Checker, t: dict, field: str, mat: int, out: _ShapeLists, materials: Materials,
          base: Path) -> dict[str, Any]:
    fname = ck.string(t["file"], f"{field}.file")
    if not fname:
        raise ck.fail(f"{field}.file", "must not be empty")
    if "scale" in t:
        s = t["scale"]
        scale = ck.vec3(s, f"{field}.scale") if isinstance(s, list) else np.full(3, ck.number(s, f"{field}.scale"))
        if np.any(scale == 0):
            raise ck.fail(f"{field}.scale", "scale factors must be non-zero")
    else:
        scale = np.ones(3)
    rot = ck.vec3(t["rotate"], f"{field}.rotate") if "rotate" in t else np.zeros(3)
    trans = ck.vec3(t["translate"], f"{field}.translate") if "translate" in t else np.zeros(3)
    normals = ck.choice(t["normals"], f"{field}.normals", ("vertex", "face")) if "normals" in t else "vertex"
    matrix = _matrix(ck, t, field) if "matrix" in t else None
    path = Path(fname)
    if not path.is_absolute():
        path = base / path
    close = t.get("close_holes", True)
    if not isinstance(close, bool):
        raise ck.fail(f"{field}.close_holes", f"must be true or false (got {_describe(close)})")
    if np.max(materials.Kt[mat]) > 0 and not close:
        raise ck.fail(f"{field}.close_holes", "a dielectric mesh must be closed (its holes are filled)")
    placed = load_mesh(path, ck.file, f"{field}.file", scale=scale, rotate=rot, translate=trans,
                       normals=normals, matrix=matrix, close=close)
    if np.max(materials.emission[mat]) > 0:
        v = placed.vertices
        area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum()
        if not area > 0:
            raise ck.fail(f"{field}.file", f"emissive mesh {path.name} has zero area after scale "
                          "(it would emit nothing and cannot be light-sampled)")
    out.add_mesh(placed, mat)
    return {"triangles": _as_float32(placed.vertices)}


_SHAPE_PARSERS = {"sphere": _sphere, "quad": _quad, "box": _box, "mesh": _mesh}
"""Each shape type's parser: it checks the shape's own keys, adds it to the lists, and returns
the geometry of its solid for the overlap check (None for a quad, which bounds nothing)."""


def _as_float32(x) -> np.ndarray:
    """``x`` rounded to float32 as the renderer stores it, in float64 for exact tests."""
    return np.asarray(x, np.float32).astype(np.float64)


def _quad_triangles(quads: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """(2Q, 3, 3) triangles of the parallelograms (corner, edge1, edge2), in float32 values."""
    tris = []
    for corner, e1, e2 in quads:
        c, a, b = _as_float32(corner), _as_float32(e1), _as_float32(e2)
        tris += [(c, c + a, c + a + b), (c, c + a + b, c + b)]
    return np.array(tris, np.float64)


def _check_overlaps(ck: _Checker, solids: list[Solid]) -> None:
    """Raise for the first pair of dielectric shapes that meet or nest (see the module doc)."""
    found = find_overlap(solids)
    if found is not None:
        first, second, how = found
        raise ck.fail(f"shapes[{second.index}]",
                      f"{second.what} {how} {first.label}: dielectric shapes must not "
                      "overlap, touch or nest (each is rendered as its own medium in air)")


def _matrix(ck: _Checker, t: dict[str, Any], field: str) -> np.ndarray:
    """A mesh's ``matrix``: 4 rows of 4 numbers, affine (last row 0 0 0 1), invertible; it
    replaces scale, rotate and translate."""
    for key in ("scale", "rotate", "translate"):
        if key in t:
            raise ck.fail(f"{field}.{key}", "give either matrix or scale/rotate/translate")
    rows = t["matrix"]
    if not (isinstance(rows, list) and len(rows) == 4 and all(isinstance(r, list) and len(r) == 4 for r in rows)):
        raise ck.fail(f"{field}.matrix", "must be 4 rows of 4 numbers")
    m = np.array([[ck.number(x, f"{field}.matrix") for x in r] for r in rows], np.float64)
    if not np.allclose(m[3], [0, 0, 0, 1]):
        raise ck.fail(f"{field}.matrix", "the last row must be [0, 0, 0, 1] (an affine transform)")
    if not abs(np.linalg.det(m[:3, :3])) > 0:
        raise ck.fail(f"{field}.matrix", "is singular")
    return m


def _read_gltfs(ck: _Checker, data: dict[str, Any], base: Path, direct: bool) -> dict[int, GltfContent]:
    """The glTF files of the scene's ``type = "gltf"`` shapes, by shape index. ``direct``: the
    scene is a glTF file itself (its errors name the glTF, not a TOML entry)."""
    out: dict[int, GltfContent] = {}
    shapes = data.get("shapes")
    if not isinstance(shapes, list):
        return out
    for i, shape in enumerate(shapes):
        if not (isinstance(shape, dict) and shape.get("type") == "gltf"):
            continue
        field = f"shapes[{i}]"
        t = ck.table(shape, field, ("type", "name") + _SHAPE_KEYS["gltf"])
        ck.require(t, field, _REQUIRED["gltf"])
        fname = ck.string(t["file"], f"{field}.file")
        approximate = t.get("approximate", False)
        if not isinstance(approximate, bool):
            raise ck.fail(f"{field}.approximate", f"must be true or false (got {_describe(approximate)})")
        path = Path(fname) if Path(fname).is_absolute() else base / fname
        if not path.is_file():
            raise ck.fail(f"{field}.file", f"glTF file not found: {path}")
        out[i] = read_gltf(path, None if direct else ck.file, f"{field}.file", approximate)
    return out


def _with_gltf_defaults(ck: _Checker, data: dict[str, Any], gltfs: dict[int, GltfContent]) -> dict[str, Any]:
    """``data`` with the glTF files' materials added, and their camera, film and GGX (so that a
    scene of glTF materials alone has one NDF) as the defaults where the TOML gives none."""
    if not gltfs:
        return data
    data = dict(data)
    materials = dict(data.get("materials", {})) if isinstance(data.get("materials", {}), dict) else {}
    for i, content in gltfs.items():
        for name, row in content.materials.items():
            if name in materials:
                raise ck.fail(f"shapes[{i}].file", f"glTF material {name!r} has the name of another material")
            materials[name] = row
    data["materials"] = materials
    first = gltfs[min(gltfs)]
    if "camera" not in data:
        cam = next((c.camera for c in gltfs.values() if c.camera is not None), None)
        if cam is None:
            raise ck.fail("camera", "missing: the glTF has no perspective camera and the TOML gives no [camera]")
        data["camera"] = cam
    cam_table = data["camera"]
    if "film" not in data and not (isinstance(cam_table, dict) and ("width" in cam_table or "height" in cam_table)):
        aspect = first.aspect or 1.0
        data["film"] = {"width": max(1, round(_GLTF_FILM_HEIGHT * aspect)), "height": _GLTF_FILM_HEIGHT}
    render = dict(data.get("render", {})) if isinstance(data.get("render", {}), dict) else data.get("render")
    if isinstance(render, dict) and "ndf" not in render:
        render["ndf"] = "ggx"  # glTF's microfacet distribution
        data["render"] = render
    return data


# --------------------------------------------------------------------------------------------
# entry points


def parse_scene(data: dict[str, Any], path: str | Path | None = None, gltf_direct: bool = False) -> Scene:
    """Validate an already-parsed TOML document and build a :class:`Scene`.

    ``path`` is the scene file: it names the file in errors and mesh ``file`` entries are
    relative to its folder (to the working directory when ``path`` is None).
    """
    file = str(path) if path is not None else "<scene>"
    ck = _Checker(file)
    ck.table(data, "", _TOP_KEYS)
    base = Path(path).parent if path is not None else Path(".")
    gltfs = _read_gltfs(ck, data, base, direct=gltf_direct)
    data = _with_gltf_defaults(ck, data, gltfs)
    film = _parse_film(ck, data)
    camera = _parse_camera(ck, data, film)
    settings = _parse_render(ck, data)
    materials = _parse_materials(ck, data, settings)
    spheres, quads, triangles, infos = _parse_shapes(ck, data, materials, base, gltfs)
    environment, materials = _parse_environment(ck, data, materials, base, settings)
    return Scene(
        path=Path(path) if path is not None else None,
        film=film,
        camera=camera,
        settings=settings,
        materials=materials,
        spheres=spheres,
        quads=quads,
        triangles=triangles,
        meshes=infos,
        environment=environment,
        notes=[n for c in gltfs.values() for n in c.notes],
    )


def load_camera(path: str | Path, film: Film) -> Camera:
    """Read a camera file: a TOML file with one ``[camera]`` table, as in a scene file (a view
    of a multi-view fit, :class:`glasspt.inverse.View`). A calibrated camera's size is its
    own ``width`` / ``height`` when it gives them, else ``film``'s (the scene's). Raises
    :class:`SceneError`."""
    p = Path(path)
    data = _read_toml(p, "camera file")
    ck = _Checker(str(p))
    ck.table(data, "", ("camera",))
    table = data.get("camera")
    own = (table.get("width"), table.get("height")) if isinstance(table, dict) else (None, None)
    if all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in own):
        film = Film(int(own[0]), int(own[1]))  # type: ignore[arg-type]
    return _parse_camera(ck, data, film)


def load_scene(path: str | Path, approximate: bool = False) -> Scene:
    """Read a TOML scene file (format in the module docstring), a glTF 2.0 file (``.gltf``,
    ``.glb``; see :mod:`glasspt.scene.gltf`) or a Mitsuba 3 XML file (``.xml``; see
    :mod:`glasspt.scene.mitsuba_xml`) into a :class:`Scene`.

    A glTF file's lights (beyond its emissive meshes) and render settings come from the TOML
    file beside it named after it plus ``.toml`` (``object.glb.toml``), if there is one: any
    scene table ([film], [camera], [render], [environment], [materials], [[shapes]]), the glTF's
    meshes added to its shapes. ``approximate`` maps what glTF has and glasspt lacks as closely
    as it can, listing each approximation in ``Scene.notes``, instead of raising.

    Raises :class:`SceneError` for a missing or unreadable file, invalid TOML or any invalid
    field.
    """
    p = Path(path)
    if p.suffix.lower() == ".xml":
        data, notes = read_mitsuba_xml(p, approximate)
        scene = parse_scene(data, p)
        scene.notes.extend(notes)
        return scene
    if p.suffix.lower() in GLTF_SUFFIXES:
        companion = p.with_name(p.name + ".toml")
        data = _read_toml(companion) if companion.is_file() else {}
        shapes = data.get("shapes", [])
        if not isinstance(shapes, list):
            raise SceneError(str(companion), "shapes", "must be an array of tables ([[shapes]])")
        data["shapes"] = [{"type": "gltf", "file": p.name, "approximate": approximate}] + shapes
        return parse_scene(data, companion if companion.is_file() else p, gltf_direct=True)
    return parse_scene(_read_toml(p), p)


def _read_toml(p: Path, kind: str = "scene file") -> dict[str, Any]:
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise SceneError(str(p), "", f"{kind} not found") from None
    except IsADirectoryError:
        raise SceneError(str(p), "", f"is a directory, not a {kind}") from None
    except OSError as e:
        raise SceneError(str(p), "", f"cannot read {kind}: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SceneError(str(p), "", f"invalid TOML: not UTF-8 text ({e.reason} at byte {e.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(str(p), "", f"invalid TOML: {' '.join(str(e).split())}") from None
    return data
