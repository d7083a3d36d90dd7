"""Writing fitted values back into scene files: the input TOML, or the input glTF's material
extensions (the inverse of the mapping in :mod:`glasspt.scene.gltf`). Both writes are atomic.

``values`` maps a material name to the fields to write, ``{"glass": {"ior": 1.51, "Kt": [r, g,
b]}}``, in glasspt's units (Kt per scene unit, alpha the Phong exponent).
"""

from __future__ import annotations

import json
import math
import os
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from glasspt.errors import SceneError, UsageError
from glasspt.io.atomic import atomic_path

from .gltf import SMOOTH_ALPHA, material_names
from .types import Camera

__all__ = ["GLTF_WRITABLE_FIELDS", "camera_table", "gltf_material_indices", "to_toml", "write_gltf_values",
           "write_toml_values"]

GLTF_WRITABLE_FIELDS = ("ior", "Kt", "alpha", "Kd", "emission")
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            raise ValueError(f"TOML scenes hold finite numbers only (got {f})")
        return repr(f)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k, ensure_ascii=False)


def to_toml(data: dict[str, Any]) -> str:
    """TOML text of a scene document (tables, arrays of tables, numbers, strings, arrays)."""
    lines: list[str] = []

    def emit(table: dict[str, Any], prefix: str) -> None:
        plain = {k: v for k, v in table.items() if not isinstance(v, dict) and not _is_table_array(v)}
        for k, v in plain.items():
            lines.append(f"{_key(k)} = {_toml_value(v)}")
        for k, v in table.items():
            name = f"{prefix}.{_key(k)}" if prefix else _key(k)
            if isinstance(v, dict):
                lines.extend(["", f"[{name}]"])
                emit(v, name)
            elif _is_table_array(v):
                for item in v:
                    lines.extend(["", f"[[{name}]]"])
                    emit(item, name)

    emit(data, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def camera_table(camera: Camera) -> dict[str, Any]:
    """The scene file's ``[camera]`` table of ``camera``, which loads back into the same camera:
    eye, target, up, fov for a look-at camera; fx, fy, cx, cy, matrix (camera-to-world, 4 rows of
    4), dist (when not zero), width and height for a calibrated one (numbers written exactly)."""
    if not camera.calibrated:
        assert camera.eye is not None and camera.target is not None and camera.up is not None
        return {"eye": [float(x) for x in camera.eye], "target": [float(x) for x in camera.target],
                "up": [float(x) for x in camera.up], "fov": float(camera.fov or 0.0)}
    assert camera.pose is not None
    t: dict[str, Any] = {"fx": float(camera.fx or 0.0), "fy": float(camera.fy or 0.0), "cx": float(camera.cx or 0.0),
                         "cy": float(camera.cy or 0.0),
                         "matrix": np.asarray(camera.pose, np.float64).tolist()}
    if camera.dist is not None and np.any(np.asarray(camera.dist) != 0):
        t["dist"] = np.asarray(camera.dist, np.float64).tolist()
    if camera.width is not None and camera.height is not None:
        t["width"], t["height"] = int(camera.width), int(camera.height)
    return t


def write_toml_values(source: str | Path, dest: str | Path, values: dict[str, dict[str, Any]]) -> Path:
    """Write the TOML scene ``source`` to ``dest`` with ``values`` put into its materials
    (comments and key order of the source are not kept; mesh paths are made relative to
    ``dest``'s folder)."""
    source, dest = Path(source), Path(dest)
    data = tomllib.loads(source.read_text(encoding="utf-8"))
    materials = data.setdefault("materials", {})
    for name, fields in values.items():
        if name not in materials:
            raise UsageError(f"--write-scene: material {name!r} is not in {source}")
        for field, v in fields.items():
            materials[name][field] = np.asarray(v, np.float64).tolist()
    for shape in data.get("shapes", []):
        if isinstance(shape, dict) and "file" in shape and not Path(shape["file"]).is_absolute():
            shape["file"] = _relative(source.parent / shape["file"], dest.parent)
    env = data.get("environment")
    if isinstance(env, dict) and "file" in env and not Path(env["file"]).is_absolute():
        env["file"] = _relative(source.parent / env["file"], dest.parent)
    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dest, suffix=".toml") as tmp:
        Path(tmp).write_text(to_toml(data), encoding="utf-8")
    return dest


def _relative(path: Path, folder: Path) -> str:
    return Path(os.path.relpath(path.resolve(), folder.resolve())).as_posix()


def gltf_material_indices(path: str | Path) -> dict[str, int]:
    """glasspt material name -> glTF material index, as :func:`glasspt.scene.gltf.read_gltf` names them."""
    import pygltflib

    return {name: i for i, name in enumerate(material_names(pygltflib.GLTF2().load(str(path))))}


def _roughness(alpha: float) -> float:
    """glTF roughness whose width roughness^2 is the width of Phong exponent ``alpha``."""
    if alpha >= SMOOTH_ALPHA:
        return 0.0
    return float(math.sqrt(math.sqrt(2.0 / (alpha + 2.0))))


def write_gltf_values(source: str | Path, dest: str | Path, values: dict[str, dict[str, Any]]) -> Path:
    """Write the glTF ``source`` to ``dest`` (``.glb`` or ``.gltf``) with ``values`` in its
    materials: ior in ``KHR_materials_ior``, Kt as ``KHR_materials_volume``'s attenuation (its
    distance kept, colour = Kt ^ distance; a distance of 1 where it was infinite), alpha as
    roughness, Kd as the base colour (metallic 0), emission as the emissive factor (its strength
    in ``KHR_materials_emissive_strength`` above 1). Everything else is kept as it is."""
    import pygltflib

    source, dest = Path(source), Path(dest)
    gltf = pygltflib.GLTF2().load(str(source))
    index = {name: i for i, name in enumerate(material_names(gltf))}  # one parse of the file
    used = set(gltf.extensionsUsed or [])
    for name, fields in values.items():
        if name not in index:
            raise UsageError(f"--write-gltf: material {name!r} is not one of {source.name}'s materials")
        mat = gltf.materials[index[name]]
        ext = dict(mat.extensions or {})
        pbr = mat.pbrMetallicRoughness or pygltflib.PbrMetallicRoughness()
        for field, v in fields.items():
            v = np.asarray(v, np.float64)
            if field == "ior":
                ext["KHR_materials_ior"] = {**ext.get("KHR_materials_ior", {}), "ior": float(v)}
                used.add("KHR_materials_ior")
            elif field == "Kt":
                vol = dict(ext.get("KHR_materials_volume", {}))
                d = float(vol.get("attenuationDistance", math.inf))
                d = 1.0 if not math.isfinite(d) else d
                vol.update(attenuationDistance=d, attenuationColor=np.clip(v ** d, 0.0, 1.0).tolist())
                ext["KHR_materials_volume"] = vol
                used.add("KHR_materials_volume")
            elif field == "alpha":
                pbr.roughnessFactor = _roughness(float(v))
            elif field == "Kd":
                pbr.baseColorFactor = [*np.clip(v, 0.0, 1.0).tolist(), 1.0]
                pbr.metallicFactor = 0.0
            elif field == "emission":
                strength = max(1.0, float(np.max(v)))
                mat.emissiveFactor = (v / strength).tolist()
                if strength > 1.0:
                    ext["KHR_materials_emissive_strength"] = {"emissiveStrength": strength}
                    used.add("KHR_materials_emissive_strength")
            else:
                raise UsageError(f"--write-gltf: {name}.{field} has no glTF field "
                                 f"(writable: {', '.join(GLTF_WRITABLE_FIELDS)})")
        mat.pbrMetallicRoughness = pbr
        mat.extensions = ext
    gltf.extensionsUsed = sorted(used)
    # self-contained output wherever it is written: buffers into the .glb's chunk, or data URIs
    binary = dest.suffix.lower() == ".glb"
    gltf.convert_buffers(pygltflib.BufferFormat.BINARYBLOB if binary else pygltflib.BufferFormat.DATAURI)
    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dest, suffix=dest.suffix) as tmp:
        if binary:
            gltf.save_binary(tmp)
        else:
            gltf.save_json(tmp)
    return dest


def check_writable_gltf(source: str | Path, fields: dict[str, list[str]]) -> None:
    """Raise the one-line error that :func:`write_gltf_values` would, before a fit: ``fields``
    maps material names to the fields that will be written."""
    try:
        index = gltf_material_indices(source)
    except Exception as e:  # pygltflib raises many types for a corrupt file
        raise SceneError(str(source), "", f"cannot read glTF: {e}") from None
    for name, fs in fields.items():
        if name not in index:
            raise UsageError(f"--write-gltf: material {name!r} is not one of {Path(source).name}'s materials")
        for f in fs:
            if f not in GLTF_WRITABLE_FIELDS:
                raise UsageError(f"--write-gltf: {name}.{f} has no glTF field (writable: "
                                 f"{', '.join(GLTF_WRITABLE_FIELDS)})")
