"""glTF 2.0 import (``.gltf`` and ``.glb``): meshes, the first perspective camera and materials.

Read with pygltflib, which keeps a file's material extensions as they are (trimesh's loader
drops ``KHR_materials_transmission``, ``_volume`` and ``_ior``, which carry the glass) and writes
the same document back (:mod:`glasspt.scene.gltf_export`). Accessors are decoded here with numpy.

Mapping (glTF units are metres; a scene unit here is the glTF's metre):

- nodes of the default scene, with their world transforms (``matrix`` or translation, rotation,
  scale); each triangle primitive becomes a mesh, repaired like a mesh file
  (:mod:`glasspt.scene.meshes`), smooth-shaded when it has ``NORMAL`` (flat otherwise, as the
  glTF specification asks);
- the first node with a perspective camera (in the order the scene's nodes are walked): eye at
  the node's origin, looking down its -Z axis with +Y up, ``fov = yfov`` in degrees;
- materials (each with ``ndf = "ggx"``, glTF's distribution): roughness r gives the
  microfacet width ``a = r^2``, stored as the Phong
  exponent ``alpha = 2 / a^2 - 2`` of the width mapping of :mod:`glasspt.bsdf.ndf` (capped at
  :data:`SMOOTH_ALPHA` for r = 0); an opaque material gets ``Kd = baseColor (1 - metallic)`` and
  ``Ks = 0.04 (1 - metallic) + baseColor metallic`` (Schlick's F0); a material with
  ``KHR_materials_transmission`` factor 1 and ``KHR_materials_volume`` is a dielectric with
  ``ior`` from ``KHR_materials_ior`` (default 1.5), ``Ks = 1`` and
  ``Kt = attenuationColor ^ (1 / attenuationDistance)`` per unit (1 when the distance is
  infinite); ``emission = emissiveFactor x KHR_materials_emissive_strength``.

Whatever has no equivalent (textures, punctual lights, a transmission factor between 0 and 1,
transmission without a volume (thin-walled), a tinted or metallic transmissive base, blending,
skins and morph targets, other material extensions) is a :class:`~glasspt.errors.SceneError`
naming the node or material and the field, unless ``approximate`` is set: then each is dropped
or rounded as :attr:`GltfContent.notes` says.
"""

from __future__ import annotations

import base64
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from glasspt.errors import SceneError

from .meshes import PlacedMesh, place_mesh_affine, repair

__all__ = ["GltfContent", "GltfMesh", "read_gltf", "SMOOTH_ALPHA", "GLTF_SUFFIXES"]

GLTF_SUFFIXES = (".gltf", ".glb")
SMOOTH_ALPHA = 1e8  # Phong exponent of roughness 0 (width 1.4e-4: a mirror to the film's resolution)
DIELECTRIC_F0 = 0.04  # glTF's specular reflectance of a non-metal
_KNOWN_MATERIAL_EXTENSIONS = ("KHR_materials_transmission", "KHR_materials_volume", "KHR_materials_ior",
                              "KHR_materials_emissive_strength")
_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_TEXTURES = ("normalTexture", "occlusionTexture", "emissiveTexture")


@dataclass
class GltfMesh:
    """One triangle primitive of a node, placed in the world."""

    label: str  # "node NAME, primitive K" for errors and overlap reports
    placed: PlacedMesh
    material: str  # glasspt material name


@dataclass
class GltfContent:
    """What :func:`read_gltf` found: glasspt material rows (as a TOML ``[materials]`` table would
    give them), meshes, the camera (a TOML ``[camera]`` table, or None), the camera's aspect
    ratio (width / height, or None) and the approximations made."""

    materials: dict[str, dict[str, Any]]
    meshes: list[GltfMesh]
    camera: dict[str, Any] | None
    aspect: float | None
    notes: list[str] = field(default_factory=list)


class _Issues:
    """Raises for an unmappable feature, or records it as an approximation."""

    def __init__(self, file: str, approximate: bool) -> None:
        self.file, self.approximate = file, approximate
        self.notes: list[str] = []

    def unmappable(self, field: str, message: str, approximation: str) -> None:
        if not self.approximate:
            raise SceneError(self.file, field, f"{message} (--approximate: {approximation})")
        self.notes.append(f"{field}: {message}: {approximation}")


def material_name(raw: str | None, index: int, taken: set[str]) -> str:
    """A glasspt material name for glTF material ``index``: its name with every character outside
    [A-Za-z0-9_-] replaced by ``_`` (a name is used as ``MATERIAL.FIELD`` on the command line),
    made unique with a numeric suffix."""
    base = re.sub(r"[^A-Za-z0-9_-]", "_", raw or "") or f"material{index}"
    name, k = base, 2
    while name in taken:
        name, k = f"{base}_{k}", k + 1
    taken.add(name)
    return name


def material_names(gltf, taken: set[str] | None = None) -> list[str]:
    """The glasspt name of each of a loaded glTF document's materials, in its order (see
    :func:`material_name`); ``taken`` collects them."""
    taken = set() if taken is None else taken
    return [material_name(m.name, i, taken) for i, m in enumerate(gltf.materials or [])]


def alpha_of_roughness(roughness: float) -> float:
    """Phong exponent whose microfacet width is ``roughness^2`` (glTF's GGX alpha)."""
    width = roughness * roughness
    if width <= math.sqrt(2.0 / (SMOOTH_ALPHA + 2.0)):
        return SMOOTH_ALPHA
    return 2.0 / (width * width) - 2.0


def _material(mat, index: int, issues: _Issues, label: str) -> dict[str, Any]:
    """The glasspt material row of glTF material ``mat``."""
    f = f"materials[{index}] ({label})"
    pbr = mat.pbrMetallicRoughness
    base = list(pbr.baseColorFactor) if pbr is not None and pbr.baseColorFactor is not None else [1.0] * 4
    metallic = float(pbr.metallicFactor) if pbr is not None and pbr.metallicFactor is not None else 1.0
    roughness = float(pbr.roughnessFactor) if pbr is not None and pbr.roughnessFactor is not None else 1.0
    if pbr is not None:
        for tex in ("baseColorTexture", "metallicRoughnessTexture"):
            if getattr(pbr, tex, None) is not None:
                issues.unmappable(f"{f}.pbrMetallicRoughness.{tex}", "textures are not supported",
                                  "ignored, the factors are used")
    for tex in _TEXTURES:
        if getattr(mat, tex, None) is not None:
            issues.unmappable(f"{f}.{tex}", "textures are not supported", "ignored")
    if (mat.alphaMode or "OPAQUE") != "OPAQUE" or base[3] < 1.0:
        issues.unmappable(f"{f}.alphaMode", f"alpha {mat.alphaMode or 'OPAQUE'} with base alpha {base[3]:g} "
                          "(glasspt surfaces are opaque or dielectric)", "alpha ignored")
    ext = dict(mat.extensions or {})
    for name in ext:
        if name not in _KNOWN_MATERIAL_EXTENSIONS:
            issues.unmappable(f"{f}.extensions.{name}", "extension not supported", "ignored")
    emission = np.asarray(mat.emissiveFactor if mat.emissiveFactor is not None else [0.0] * 3, np.float64)
    strength = float(ext.get("KHR_materials_emissive_strength", {}).get("emissiveStrength", 1.0))
    row: dict[str, Any] = {"alpha": alpha_of_roughness(roughness), "emission": (emission * strength).tolist(),
                           "ndf": "ggx"}
    tr = ext.get("KHR_materials_transmission", {})
    t = float(tr.get("transmissionFactor", 0.0))
    if "transmissionTexture" in tr:
        issues.unmappable(f"{f}.extensions.KHR_materials_transmission.transmissionTexture",
                          "textures are not supported", "ignored, the factor is used")
    if 0.0 < t < 1.0:
        issues.unmappable(f"{f}.extensions.KHR_materials_transmission.transmissionFactor",
                          f"{t:g} is between 0 and 1 (a material is opaque or a dielectric)",
                          f"rounded to {1 if t >= 0.5 else 0}")
        t = 1.0 if t >= 0.5 else 0.0
    rgb = np.asarray(base[:3], np.float64)
    if t == 0.0:
        row["Kd"] = (rgb * (1.0 - metallic)).tolist()
        row["Ks"] = (DIELECTRIC_F0 * (1.0 - metallic) + rgb * metallic).tolist()
        return row
    vol = ext.get("KHR_materials_volume")
    if vol is None:
        issues.unmappable(f"{f}.extensions.KHR_materials_volume", "transmission without a volume is a "
                          "thin-walled surface (glasspt's dielectrics are solids)", "treated as a solid")
        vol = {}
    if "thicknessTexture" in vol:
        issues.unmappable(f"{f}.extensions.KHR_materials_volume.thicknessTexture", "textures are not supported",
                          "ignored (the traced geometry gives the thickness)")
    if metallic != 0.0 or np.any(rgb != 1.0):
        issues.unmappable(f"{f}.pbrMetallicRoughness", f"a transmissive material with metallic {metallic:g} and "
                          f"base colour {rgb.tolist()} (glasspt's glass has no surface tint)",
                          "the base colour and metallic are ignored")
    colour = np.asarray(vol.get("attenuationColor", [1.0, 1.0, 1.0]), np.float64)
    distance = float(vol.get("attenuationDistance", math.inf))
    if not distance > 0:
        raise SceneError(issues.file, f"{f}.extensions.KHR_materials_volume.attenuationDistance",
                         f"must be > 0 (got {distance:g})")
    if np.any(colour <= 0.0):
        issues.unmappable(f"{f}.extensions.KHR_materials_volume.attenuationColor",
                          f"a channel of 0 ({colour.tolist()}) absorbs everything, which glasspt reads as opaque",
                          "raised to 1e-6")
        colour = np.maximum(colour, 1e-6)
    kt = np.ones(3) if math.isinf(distance) else colour ** (1.0 / distance)
    row.update(Kd=0.0, Ks=1.0, Kt=kt.tolist(), ior=float(ext.get("KHR_materials_ior", {}).get("ior", 1.5)))
    return row


def _buffer_bytes(gltf, index: int, folder: Path, file: str) -> bytes:
    buf = gltf.buffers[index]
    uri = buf.uri
    if uri is None:
        blob = gltf.binary_blob()
        if blob is None:
            raise SceneError(file, f"buffers[{index}]", "no uri and no binary chunk")
        return blob
    if uri.startswith("data:"):
        try:
            return base64.b64decode(uri.split(",", 1)[1])
        except (IndexError, ValueError):
            raise SceneError(file, f"buffers[{index}].uri", "malformed data URI") from None
    path = folder / uri
    try:
        return path.read_bytes()
    except OSError as e:
        raise SceneError(file, f"buffers[{index}].uri", f"cannot read {path}: {e.strerror or e}") from None


def _accessor(gltf, index: int, buffers: dict, folder: Path, file: str) -> np.ndarray:
    """(count, width) array of accessor ``index`` (float64 for floats, int64 for integers)."""
    f = f"accessors[{index}]"
    try:
        acc = gltf.accessors[index]
    except (IndexError, TypeError):
        raise SceneError(file, f, "no such accessor") from None
    if acc.sparse is not None:
        raise SceneError(file, f"{f}.sparse", "sparse accessors are not supported")
    if acc.componentType not in _COMPONENTS or acc.type not in _WIDTHS:
        raise SceneError(file, f, f"unsupported component type {acc.componentType} / {acc.type}")
    dtype = np.dtype(_COMPONENTS[acc.componentType]).newbyteorder("<")
    width = _WIDTHS[acc.type]
    if acc.bufferView is None:
        return np.zeros((acc.count, width))
    view = gltf.bufferViews[acc.bufferView]
    if view.buffer not in buffers:
        buffers[view.buffer] = _buffer_bytes(gltf, view.buffer, folder, file)
    data = buffers[view.buffer]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    stride = view.byteStride or dtype.itemsize * width
    end = start + stride * (acc.count - 1) + dtype.itemsize * width if acc.count else start
    if end > len(data) or end > (view.byteOffset or 0) + view.byteLength:
        raise SceneError(file, f, "reaches past the end of its buffer view (a truncated or corrupt file)")
    rows = np.ndarray((acc.count, width), dtype, buffer=data, offset=start, strides=(stride, dtype.itemsize))
    out = rows.astype(np.float64 if dtype.kind == "f" else np.int64)
    if dtype.kind == "f" and not np.all(np.isfinite(out)):
        raise SceneError(file, f, "non-finite (NaN/Inf) values")
    return out


def _quaternion_matrix(q) -> np.ndarray:
    x, y, z, w = (float(c) for c in q)
    n = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def node_matrix(node) -> np.ndarray:
    """(4, 4) local transform of a glTF node (``matrix`` is column-major)."""
    if node.matrix is not None and list(node.matrix) != [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]:
        return np.asarray(node.matrix, np.float64).reshape(4, 4).T
    m = np.eye(4)
    s = np.asarray(node.scale if node.scale is not None else [1.0, 1.0, 1.0], np.float64)
    r = _quaternion_matrix(node.rotation) if node.rotation is not None else np.eye(3)
    m[:3, :3] = r @ np.diag(s)
    m[:3, 3] = np.asarray(node.translation if node.translation is not None else [0.0, 0.0, 0.0], np.float64)
    return m


def _camera(cam, world: np.ndarray, label: str, issues: _Issues) -> tuple[dict[str, Any] | None, float | None]:
    """A TOML ``[camera]`` table and the aspect ratio of a glTF camera at node transform ``world``."""
    if cam.type != "perspective" or cam.perspective is None:
        issues.unmappable(f"{label}.camera", f"a {cam.type} camera (glasspt's camera is a pinhole)", "skipped")
        return None, None
    eye = world[:3, 3]
    forward = world[:3, :3] @ np.array([0.0, 0.0, -1.0])
    up = world[:3, :3] @ np.array([0.0, 1.0, 0.0])
    table = {"eye": eye.tolist(), "target": (eye + forward / np.linalg.norm(forward)).tolist(), "up": up.tolist(),
             "fov": math.degrees(float(cam.perspective.yfov))}
    return table, (float(cam.perspective.aspectRatio) if cam.perspective.aspectRatio else None)


def _primitive(gltf, prim, world: np.ndarray, label: str, buffers: dict, path: Path, file: str,
               issues: _Issues) -> PlacedMesh:
    """One triangle primitive, repaired and placed by the node transform ``world``."""
    if (prim.mode if prim.mode is not None else 4) != 4:
        raise SceneError(file, f"{label}.mode", f"primitive mode {prim.mode} is not triangles (4)")
    if prim.targets:
        issues.unmappable(f"{label}.targets", "morph targets are not supported", "ignored")
    if prim.attributes.POSITION is None:
        raise SceneError(file, f"{label}.attributes.POSITION", "missing")
    v = _accessor(gltf, prim.attributes.POSITION, buffers, path.parent, file)
    faces: np.ndarray  # flat indices, then (F, 3)
    if prim.indices is not None:
        faces = _accessor(gltf, prim.indices, buffers, path.parent, file).reshape(-1)
    else:
        faces = np.arange(len(v))
    if faces.size % 3 or faces.size == 0 or faces.min() < 0 or faces.max() >= len(v):
        raise SceneError(file, f"{label}.indices", "not a list of triangles indexing POSITION")
    faces = faces.reshape(-1, 3)
    normals = None
    if prim.attributes.NORMAL is not None:
        n = _accessor(gltf, prim.attributes.NORMAL, buffers, path.parent, file)
        if n.shape != v.shape:
            raise SceneError(file, f"{label}.attributes.NORMAL", "not one normal per position")
        length = np.linalg.norm(n, axis=1, keepdims=True)
        normals = (n / np.maximum(length, 1e-300))[faces] if np.all(length > 1e-12) else None
    repaired = repair(v, faces, normals, label, file, label)
    shading = "vertex" if normals is not None else "face"
    try:
        return place_mesh_affine(repaired, world[:3, :3], world[:3, 3], shading, file=f"{path.name} {label}")
    except ValueError as e:
        raise SceneError(file, f"{label}.matrix", str(e)) from None


def _load(path: Path, file: str):
    import pygltflib

    if not path.exists():
        raise SceneError(file, "", "glTF file not found")
    try:
        return pygltflib.GLTF2().load(str(path))
    except Exception as e:  # pygltflib raises many types for a corrupt file
        raise SceneError(file, "", f"cannot read glTF: {' '.join(str(e).split()) or type(e).__name__}") from None


def read_gltf(path: str | Path, scene_file: str | None = None, field: str = "", approximate: bool = False
              ) -> GltfContent:
    """Read a glTF 2.0 file (see the module docstring). Errors name ``scene_file`` and ``field``
    (the including TOML's shape entry) when given, the glTF file itself otherwise."""
    path = Path(path)
    file = str(path) if scene_file is None else f"{scene_file}: {field} ({path.name})"
    gltf = _load(path, file)
    issues = _Issues(file, approximate)
    if gltf.extensionsRequired:
        for name in gltf.extensionsRequired:
            if name not in _KNOWN_MATERIAL_EXTENSIONS:
                raise SceneError(file, f"extensionsRequired.{name}", "required extension not supported")
    taken: set[str] = set()
    names = material_names(gltf, taken)
    rows: dict[str, dict[str, Any]] = {}
    default = None
    meshes: list[GltfMesh] = []
    camera, aspect = None, None
    buffers: dict[int, bytes] = {}
    scenes = gltf.scenes or []
    roots = scenes[gltf.scene or 0].nodes if scenes else list(range(len(gltf.nodes or [])))
    stack = [(int(n), np.eye(4)) for n in reversed(roots or [])]
    seen: set[int] = set()
    while stack:
        index, parent = stack.pop()
        if index in seen or index >= len(gltf.nodes or []):
            raise SceneError(file, f"nodes[{index}]", "missing, or a node reached twice (the node tree has a cycle)")
        seen.add(index)
        node = gltf.nodes[index]
        world = parent @ node_matrix(node)
        label = f"nodes[{index}] ({node.name or 'unnamed'})"
        if node.skin is not None or getattr(node, "weights", None):
            issues.unmappable(f"{label}.skin", "skins and morph weights are not supported", "the rest pose is used")
        if node.extensions and "KHR_lights_punctual" in node.extensions:
            issues.unmappable(f"{label}.extensions.KHR_lights_punctual", "punctual lights are not supported "
                              "(add sphere lights in the companion TOML)", "dropped")
        if node.camera is not None and camera is None:
            camera, aspect = _camera(gltf.cameras[node.camera], world, label, issues)
        if node.mesh is not None:
            for k, prim in enumerate(gltf.meshes[node.mesh].primitives):
                plabel = f"{label}.mesh.primitives[{k}]"
                placed = _primitive(gltf, prim, world, plabel, buffers, path, file, issues)
                if prim.material is None:
                    if default is None:
                        default = material_name("gltf_default", -1, taken)
                        rows[default] = {"Kd": 0.0, "Ks": 1.0, "alpha": alpha_of_roughness(1.0), "ndf": "ggx"}
                    mname = default
                else:
                    if not 0 <= prim.material < len(names):
                        raise SceneError(file, f"{plabel}.material", f"no material {prim.material}")
                    mname = names[prim.material]
                    if mname not in rows:
                        rows[mname] = _material(gltf.materials[prim.material], prim.material, issues, mname)
                meshes.append(GltfMesh(f"{path.name} {label}", placed, mname))
        for child in reversed(node.children or []):
            stack.append((int(child), world))
    if not meshes:
        raise SceneError(file, "meshes", "the default scene has no triangle meshes")
    return GltfContent(rows, meshes, camera, aspect, issues.notes)
