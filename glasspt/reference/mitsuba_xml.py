"""A glasspt scene written as a Mitsuba 3 XML scene file (``glasspt convert --to mitsuba``).

The same translation as :func:`glasspt.reference.mitsuba_scene.mitsuba_scene_dict` (its module
docstring gives the model mapping and what is refused), written as XML without Mitsuba itself:
spheres stay spheres; quads and mesh triangles go to binary PLY files in a folder beside the XML
(one per material and kind, corners unshared so that each keeps glasspt's shading normal).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from ..io.atomic import atomic_path
from ..scene.types import Scene
from .mitsuba_scene import _material, mitsuba_environment, mitsuba_sensor, triangle_groups

__all__ = ["write_mitsuba_xml", "write_ply"]

_OBJECT_TAGS = {"bsdf": "bsdf", "interior": "medium", "exterior": "medium", "emitter": "emitter",
                "film": "film", "sampler": "sampler", "rfilter": "rfilter"}


def _numbers(v) -> str:
    return ", ".join(repr(float(x)) for x in v)


def _add(parent: ET.Element, key: str, v: Any) -> None:
    if isinstance(v, dict) and v.get("type") == "rgb":
        ET.SubElement(parent, "rgb", name=key, value=_numbers(v["value"]))
    elif isinstance(v, dict):
        attrs = {"type": v["type"]}
        if key in ("interior", "exterior"):
            attrs["name"] = key
        child = ET.SubElement(parent, _OBJECT_TAGS[key], attrs)
        for k, x in v.items():
            if k != "type":
                _add(child, k, x)
    elif isinstance(v, bool):
        ET.SubElement(parent, "boolean", name=key, value="true" if v else "false")
    elif isinstance(v, (int, np.integer)):
        ET.SubElement(parent, "integer", name=key, value=str(int(v)))
    elif isinstance(v, (float, np.floating)):
        ET.SubElement(parent, "float", name=key, value=repr(float(v)))
    elif isinstance(v, str):
        ET.SubElement(parent, "string", name=key, value=v)
    elif isinstance(v, (list, tuple, np.ndarray)) and len(v) == 3:
        ET.SubElement(parent, "point", name=key, value=_numbers(v))
    else:
        raise TypeError(f"no Mitsuba XML form for {key} = {v!r}")


def write_ply(path: Path, triangles: np.ndarray, normals: np.ndarray | None) -> None:
    """Binary little-endian PLY of (T, 3, 3) triangles with unshared corners (and (T, 3, 3)
    corner normals), written atomically."""
    t = len(triangles)
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {3 * t}"]
    head += [f"property float {p}" for p in props]
    head += [f"element face {t}", "property list uchar int vertex_indices", "end_header"]
    verts = np.ascontiguousarray(triangles, np.float32).reshape(-1, 3)
    if normals is not None:
        verts = np.concatenate([verts, np.ascontiguousarray(normals, np.float32).reshape(-1, 3)], axis=1)
    faces = np.zeros(t, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = np.arange(3 * t, dtype=np.int32).reshape(t, 3)
    with atomic_path(path, suffix=".ply") as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(head) + "\n").encode("ascii"))
            f.write(verts.astype("<f4").tobytes())
            f.write(faces.tobytes())


def write_mitsuba_xml(scene: Scene, dest: str | Path, *, width: int | None = None, height: int | None = None,
                      max_depth: int | None = None, spp: int | None = None, aligned: bool = True) -> list[Path]:
    """Write ``scene`` as Mitsuba 3 XML to ``dest`` and its meshes to ``DEST_STEM_meshes/``;
    returns the files written. Raises :class:`glasspt.reference.mitsuba_scene.ReferenceError_`
    for a model Mitsuba cannot express (``aligned=False``: its nearest, as for timings)."""
    dest = Path(dest)
    w, h = int(width or scene.film.width), int(height or scene.film.height)
    depth = int(scene.settings.max_depth if max_depth is None else max_depth)
    mats = [_material(scene, i, aligned, False) for i in range(len(scene.materials.names))]
    root = ET.Element("scene", version="3.0.0")
    integ = ET.SubElement(root, "integrator", type="volpath")
    _add(integ, "max_depth", depth + 1)
    _add(integ, "rr_depth", scene.settings.rr_depth + 1)
    _add(integ, "hide_emitters", False)
    cam = mitsuba_sensor(scene, w, h, aligned)
    sensor = ET.SubElement(root, "sensor", type="perspective")
    _add(sensor, "fov", cam.fov)
    _add(sensor, "fov_axis", "y")
    for key, value in cam.offsets().items():
        _add(sensor, key, value)
    tr = ET.SubElement(sensor, "transform", name="to_world")
    if cam.look_at is not None:
        origin, target, up = cam.look_at
        ET.SubElement(tr, "lookat", origin=_numbers(origin), target=_numbers(target), up=_numbers(up))
    else:
        ET.SubElement(tr, "matrix", value=" ".join(repr(float(x)) for x in cam.to_world.ravel()))
    _add(sensor, "sampler", {"type": "independent", "sample_count": int(spp or scene.settings.spp)})
    _add(sensor, "film", {"type": "hdrfilm", "width": w, "height": h, "pixel_format": "rgb",
                          "component_format": "float32", "rfilter": {"type": "box"}})

    def shape(kind: str, mat: int, props: dict[str, Any]) -> None:
        el = ET.SubElement(root, "shape", type=kind)
        for k, v in props.items():
            _add(el, k, v)
        bsdf, medium, emitter = mats[mat]
        _add(el, "bsdf", bsdf)
        if medium is not None:
            _add(el, "interior", medium)
        if emitter is not None:
            _add(el, "emitter", emitter)

    sp = scene.spheres
    for k in range(len(sp.radius)):
        shape("sphere", int(sp.material[k]), {"center": sp.center[k], "radius": float(sp.radius[k])})
    folder = dest.with_name(dest.stem + "_meshes")
    written: list[Path] = []
    for key, mat, tris, normals in triangle_groups(scene):
        folder.mkdir(parents=True, exist_ok=True)
        ply = folder / f"{key}.ply"
        write_ply(ply, tris, normals)
        written.append(ply)
        shape("ply", mat, {"filename": f"{folder.name}/{ply.name}", "face_normals": normals is None})
    environment = mitsuba_environment(scene)
    if environment is not None:
        _add(root, "emitter", environment)
    ET.indent(root)
    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dest, suffix=".xml") as tmp:
        ET.ElementTree(root).write(tmp, encoding="utf-8", xml_declaration=True)
    return [dest, *written]
