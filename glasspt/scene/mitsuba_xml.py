"""Mitsuba 3 XML import: the part of a Mitsuba scene that glasspt can express, read into the
same scene document a TOML file gives (then :func:`glasspt.scene.loader.parse_scene`).

Read (anything else is a one-line :class:`~glasspt.errors.SceneError` naming the element and
the field, unless ``approximate``, which drops or rounds it and lists it in ``Scene.notes``):

- ``<integrator>`` ``path`` / ``volpath``: ``max_depth`` (Mitsuba counts path segments, glasspt
  scattering events: one less) and ``rr_depth`` likewise;
- ``<sensor type="perspective">``: ``fov`` with ``fov_axis`` (x, the default, or y), a
  ``to_world`` transform (eye at its origin, looking down its +Z with +Y up), the ``hdrfilm``'s
  width and height and the sampler's ``sample_count`` (spp); ``principal_point_offset_x`` /
  ``_y`` other than 0 give a calibrated camera (``fx = fy``, ``cx = (0.5 - offset_x) W - 0.5``,
  ``cy`` likewise, ``matrix`` the ``to_world`` with x and y negated), a look-at one otherwise;
- BSDFs (top level with an ``id`` and ``<ref>``, or inside a shape; ``twosided`` around an
  opaque one is dropped, glasspt's opaque surfaces being two-sided): ``diffuse``
  (``reflectance``), ``roughconductor`` / ``conductor`` with ``material = "none"`` (F = 1 times
  ``specular_reflectance``), ``roughdielectric`` / ``dielectric`` (``int_ior / ext_ior``, as
  numbers or Mitsuba's names, ``specular_reflectance``); rough models by ``distribution`` (ggx,
  beckmann) and isotropic ``alpha`` (the microfacet width), smooth ones at glasspt's smooth
  limit;
- an ``interior`` ``homogeneous`` medium of ``albedo = 0``: ``Kt = exp(-sigma_t * scale)`` per
  unit;
- shapes ``sphere`` (``center``, ``radius``, or a ``to_world`` of uniform scale),
  ``rectangle`` (the [-1, 1]^2 square of z = 0 under ``to_world``), ``obj`` / ``ply``
  (``filename``, ``to_world``, ``face_normals``), each with an ``area`` emitter's ``radiance``
  as emission;
- a ``constant`` emitter as a constant sky.

Colours are ``rgb`` or a single ``float`` (grey); spectra and textures are not read.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from glasspt.errors import SceneError

from .gltf import SMOOTH_ALPHA

__all__ = ["read_mitsuba_xml", "MITSUBA_IORS"]

#: Mitsuba's named indices of refraction that the importer knows.
MITSUBA_IORS = {"vacuum": 1.0, "helium": 1.000036, "hydrogen": 1.000132, "air": 1.000277, "water": 1.3330,
                "acetone": 1.36, "ethanol": 1.361, "fused quartz": 1.458, "pyrex": 1.470,
                "acrylic glass": 1.49, "polypropylene": 1.49, "bk7": 1.5046, "sodium chloride": 1.544,
                "amber": 1.55, "pet": 1.575, "diamond": 2.419}
_DEFAULT_INT_IOR, _DEFAULT_EXT_IOR = MITSUBA_IORS["bk7"], MITSUBA_IORS["air"]


class _Reader:
    def __init__(self, file: str, approximate: bool) -> None:
        self.file, self.approximate = file, approximate
        self.notes: list[str] = []
        self.defaults: dict[str, str] = {}

    def fail(self, where: str, message: str) -> SceneError:
        return SceneError(self.file, where, message)

    def unmappable(self, where: str, message: str, approximation: str) -> None:
        if not self.approximate:
            raise self.fail(where, f"{message} (--approximate: {approximation})")
        self.notes.append(f"{where}: {message}: {approximation}")

    def text(self, el: ET.Element, attr: str = "value") -> str:
        raw = el.get(attr, "")
        return re.sub(r"\$(\w+)", lambda m: self.defaults.get(m.group(1), m.group(0)), raw)

    def props(self, el: ET.Element, where: str) -> dict[str, Any]:
        """Named properties of ``el``: floats, ints, strings, booleans, rgb (3,), points (3,),
        transforms (4, 4), and nested objects as ("tag", element)."""
        out: dict[str, Any] = {}
        for child in el:
            tag = child.tag
            name = child.get("name") or f"{tag}{len(out)}"
            f = f"{where}.{child.get('name') or tag}"
            try:
                if tag == "float":
                    out[name] = float(self.text(child))
                elif tag == "integer":
                    out[name] = int(self.text(child))
                elif tag == "string":
                    out[name] = self.text(child)
                elif tag == "boolean":
                    out[name] = self.text(child).strip().lower() == "true"
                elif tag in ("rgb", "point", "vector"):
                    if child.get("value") is None and tag != "rgb":
                        v = [float(self.text(child, k) or 0.0) for k in ("x", "y", "z")]
                    else:
                        v = [float(x) for x in re.split(r"[,\s]+", self.text(child).strip()) if x]
                    out[name] = np.array(v * 3 if len(v) == 1 else v, np.float64)
                    if out[name].shape != (3,):
                        raise self.fail(f, f"expected 3 numbers, got {len(v)}")
                elif tag == "transform":
                    out[name] = self.transform(child, f)
                elif tag in ("spectrum", "texture"):
                    self.unmappable(f, f"{tag}s are not supported", "ignored")
                else:
                    out[name] = (tag, child)
            except ValueError as e:
                raise self.fail(f, f"not a number: {' '.join(str(e).split())}") from None
        return out

    def transform(self, el: ET.Element, where: str) -> np.ndarray:
        m = np.eye(4)
        for op in el:
            t = np.eye(4)
            if op.tag == "translate":
                t[:3, 3] = self._xyz(op, 0.0)
            elif op.tag == "scale":
                s = self._xyz(op, 1.0, uniform=True)
                t[:3, :3] = np.diag(s)
            elif op.tag == "rotate":
                axis = self._xyz(op, 0.0)
                t[:3, :3] = _axis_angle(axis, math.radians(float(self.text(op, "angle") or 0.0)))
            elif op.tag == "matrix":
                t = np.array([float(x) for x in re.split(r"[,\s]+", self.text(op).strip()) if x]).reshape(4, 4)
            elif op.tag == "lookat":
                t = _look_at(*(np.array([float(x) for x in re.split(r"[,\s]+", self.text(op, k).strip()) if x])
                               for k in ("origin", "target", "up")))
            else:
                raise self.fail(f"{where}.{op.tag}", "unknown transform operation")
            m = t @ m
        return m

    def _xyz(self, op: ET.Element, default: float, uniform: bool = False) -> np.ndarray:
        if uniform and op.get("value") is not None:
            return np.full(3, float(self.text(op)))
        if op.get("value") is not None:
            return np.array([float(x) for x in re.split(r"[,\s]+", self.text(op).strip()) if x])
        return np.array([float(self.text(op, k) or default) for k in ("x", "y", "z")])


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def _look_at(origin: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    d = (target - origin) / np.linalg.norm(target - origin)
    left = np.cross(up / np.linalg.norm(up), d)
    left /= np.linalg.norm(left)
    new_up = np.cross(d, left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, new_up, d, origin
    return m


def _phong(width: float) -> float:
    return SMOOTH_ALPHA if width <= 0 else min(SMOOTH_ALPHA, 2.0 / (width * width) - 2.0)


def _ior(rd: _Reader, p: dict, key: str, default: float, where: str) -> float:
    v = p.get(key, default)
    if isinstance(v, str):
        if v.lower() not in MITSUBA_IORS:
            raise rd.fail(f"{where}.{key}", f"unknown named ior {v!r} (known: {', '.join(MITSUBA_IORS)})")
        return MITSUBA_IORS[v.lower()]
    return float(v)


def _colour(p: dict, key: str, default: float) -> list[float]:
    v = p.get(key, default)
    return np.broadcast_to(np.asarray(v, np.float64), (3,)).tolist()


def _bsdf(rd: _Reader, el: ET.Element, where: str) -> dict[str, Any]:
    """A glasspt material row (TOML form) of a Mitsuba BSDF element."""
    kind = el.get("type")
    p = rd.props(el, where)
    if kind == "twosided":
        inner = [v for v in p.values() if isinstance(v, tuple) and v[0] == "bsdf"]
        if len(inner) != 1:
            raise rd.fail(where, "twosided needs exactly one nested bsdf")
        return _bsdf(rd, inner[0][1], f"{where}.bsdf")
    for key in ("alpha_u", "alpha_v"):
        if key in p:
            rd.unmappable(f"{where}.{key}", "anisotropic roughness is not supported", "the mean width is used")
            p["alpha"] = 0.5 * (p.get("alpha_u", 0.1) + p.get("alpha_v", 0.1))
    rough = kind in ("roughconductor", "roughdielectric", "roughplastic")
    ndf = p.get("distribution", "beckmann") if rough else "ggx"
    if ndf not in ("ggx", "beckmann"):
        raise rd.fail(f"{where}.distribution", f"unknown distribution {ndf!r} (ggx or beckmann)")
    alpha = _phong(float(p.get("alpha", 0.1))) if rough else SMOOTH_ALPHA
    if kind == "diffuse":
        return {"Kd": _colour(p, "reflectance", 0.5)}
    if kind in ("roughconductor", "conductor"):
        if p.get("material", "Cu") != "none":
            rd.unmappable(f"{where}.material", f"conductor {p.get('material', 'Cu')!r} (glasspt has no complex-ior "
                          "Fresnel; material = \"none\" is F = 1)", "F = 1 times specular_reflectance")
        return {"Ks": _colour(p, "specular_reflectance", 1.0), "alpha": alpha, "ndf": ndf, "fresnel": "none"}
    if kind in ("roughdielectric", "dielectric"):
        if "specular_transmittance" in p and not np.allclose(p["specular_transmittance"], 1.0):
            rd.unmappable(f"{where}.specular_transmittance", "a tinted transmission (glasspt tints by Kt inside)",
                          "ignored")
        ior = _ior(rd, p, "int_ior", _DEFAULT_INT_IOR, where) / _ior(rd, p, "ext_ior", _DEFAULT_EXT_IOR, where)
        return {"Ks": _colour(p, "specular_reflectance", 1.0), "alpha": alpha, "ndf": ndf, "fresnel": "exact",
                "ior": ior, "Kt": [1.0, 1.0, 1.0]}
    if kind in ("roughplastic", "plastic"):
        rd.unmappable(where, f"bsdf {kind!r} (a coated diffuse base has no glasspt equivalent)",
                      "Lambert plus a Schlick lobe of the coat's normal-incidence reflectance")
        ior = _ior(rd, p, "int_ior", 1.49, where) / _ior(rd, p, "ext_ior", _DEFAULT_EXT_IOR, where)
        return {"Kd": _colour(p, "diffuse_reflectance", 0.5), "Ks": ((ior - 1.0) / (ior + 1.0)) ** 2,
                "alpha": _phong(float(p.get("alpha", 0.1))) if kind == "roughplastic" else SMOOTH_ALPHA,
                "ndf": ndf if kind == "roughplastic" else "ggx", "fresnel": "schlick"}
    raise rd.fail(where, f"bsdf {kind!r} is not supported (diffuse, roughconductor, conductor, roughdielectric, "
                  "dielectric, twosided; roughplastic with --approximate)")


def _medium_kt(rd: _Reader, el: ET.Element, where: str) -> list[float]:
    if el.get("type") != "homogeneous":
        raise rd.fail(where, f"medium {el.get('type')!r} is not supported (homogeneous)")
    p = rd.props(el, where)
    if np.any(np.asarray(p.get("albedo", 0.75)) != 0):
        rd.unmappable(f"{where}.albedo", "a scattering medium (glasspt's media only absorb)", "albedo 0")
    sigma = np.broadcast_to(np.asarray(p.get("sigma_t", 1.0), np.float64), (3,)) * float(p.get("scale", 1.0))
    return np.exp(-sigma).tolist()


def read_mitsuba_xml(path: str | Path, approximate: bool = False) -> tuple[dict[str, Any], list[str]]:
    """The scene document (as a TOML file would give it) of a Mitsuba XML file, and the
    approximations made."""
    path = Path(path)
    file = str(path)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise SceneError(file, "", "scene file not found") from None
    except (ET.ParseError, OSError) as e:
        raise SceneError(file, "", f"invalid XML: {' '.join(str(e).split())}") from None
    if root.tag != "scene":
        raise SceneError(file, root.tag, "the root element must be <scene>")
    rd = _Reader(file, approximate)
    data: dict[str, Any] = {"render": {"ndf": "ggx", "fresnel": "exact"}, "materials": {}, "shapes": []}
    named: dict[str, ET.Element] = {}
    counts: dict[str, int] = {}
    for el in root:
        where = f"{el.tag}[{counts.get(el.tag, 0)}]" + (f" ({el.get('id')})" if el.get("id") else "")
        counts[el.tag] = counts.get(el.tag, 0) + 1
        if el.tag == "default":
            rd.defaults[el.get("name", "")] = el.get("value", "")
        elif el.tag == "bsdf":
            if not el.get("id"):
                raise rd.fail(where, "a top-level bsdf needs an id")
            named[el.get("id", "")] = el
        elif el.tag == "integrator":
            _integrator(rd, el, where, data)
        elif el.tag == "sensor":
            _sensor(rd, el, where, data)
        elif el.tag == "shape":
            _shape(rd, el, where, data, named, path.parent)
        elif el.tag == "emitter":
            _emitter(rd, el, where, data)
        else:
            rd.unmappable(where, f"<{el.tag}> is not supported", "ignored")
    if "camera" not in data:
        raise SceneError(file, "sensor", "missing: the scene has no perspective sensor")
    return data, rd.notes


def _integrator(rd: _Reader, el: ET.Element, where: str, data: dict) -> None:
    if el.get("type") not in ("path", "volpath"):
        rd.unmappable(where, f"integrator {el.get('type')!r} (glasspt is a path tracer)", "path tracing")
    p = rd.props(el, where)
    depth = int(p.get("max_depth", -1))
    if depth < 0:
        rd.unmappable(f"{where}.max_depth", "unbounded depth", "64 scattering events")
        depth = 65
    if depth < 2:
        raise rd.fail(f"{where}.max_depth", f"{depth} leaves no scattering event")
    data["render"]["max_depth"] = depth - 1
    data["render"]["rr_depth"] = max(0, int(p.get("rr_depth", 5)) - 1)


def _sensor(rd: _Reader, el: ET.Element, where: str, data: dict) -> None:
    if el.get("type") != "perspective":
        raise rd.fail(where, f"sensor {el.get('type')!r} is not supported (perspective)")
    p = rd.props(el, where)
    film = next((v[1] for v in p.values() if isinstance(v, tuple) and v[0] == "film"), None)
    fp = rd.props(film, f"{where}.film") if film is not None else {}
    w, h = int(fp.get("width", 768)), int(fp.get("height", 576))
    fov = float(p.get("fov", 39.3077))
    axis = p.get("fov_axis", "x")
    if axis == "x":
        fov = math.degrees(2.0 * math.atan(math.tan(math.radians(fov) / 2.0) * h / w))
    elif axis != "y":
        raise rd.fail(f"{where}.fov_axis", f"{axis!r} is not supported (x or y)")
    m = p.get("to_world", np.eye(4))
    ox, oy = float(p.get("principal_point_offset_x", 0.0)), float(p.get("principal_point_offset_y", 0.0))
    if ox != 0 or oy != 0:  # an off-centre camera: glasspt's calibrated form
        f = (h / 2.0) / math.tan(math.radians(fov) / 2.0)
        pose = m @ np.diag([-1.0, -1.0, 1.0, 1.0])  # Mitsuba's camera axes (x left, y up) -> OpenCV's
        data["camera"] = {"fx": f, "fy": f, "cx": (0.5 - ox) * w - 0.5, "cy": (0.5 - oy) * h - 0.5,
                          "matrix": pose.tolist()}
    else:
        eye = m[:3, 3]
        forward = m[:3, :3] @ np.array([0.0, 0.0, 1.0])
        data["camera"] = {"eye": eye.tolist(), "target": (eye + forward / np.linalg.norm(forward)).tolist(),
                          "up": (m[:3, :3] @ np.array([0.0, 1.0, 0.0])).tolist(), "fov": fov}
    data["film"] = {"width": w, "height": h}
    sampler = next((v[1] for v in p.values() if isinstance(v, tuple) and v[0] == "sampler"), None)
    if sampler is not None:
        sp = rd.props(sampler, f"{where}.sampler")
        if "sample_count" in sp:
            data["render"]["spp"] = int(sp["sample_count"])


def _shape(rd: _Reader, el: ET.Element, where: str, data: dict, named: dict, folder: Path) -> None:
    kind = el.get("type")
    p = rd.props(el, where)
    nested = {tag: child for tag, child in (v for v in p.values() if isinstance(v, tuple))}
    ref = next((c for t, c in (v for v in p.values() if isinstance(v, tuple)) if t == "ref"), None)
    if "bsdf" in nested:
        row = _bsdf(rd, nested["bsdf"], f"{where}.bsdf")
    elif ref is not None:
        if ref.get("id") not in named:
            raise rd.fail(f"{where}.ref", f"no bsdf with id {ref.get('id')!r}")
        row = _bsdf(rd, named[ref.get("id", "")], f"bsdf ({ref.get('id')})")
    else:
        row = {"Kd": [0.5, 0.5, 0.5]}  # Mitsuba's default bsdf
    if "medium" in nested:
        if "Kt" not in row:
            raise rd.fail(f"{where}.interior", "an interior medium needs a dielectric bsdf")
        row["Kt"] = _medium_kt(rd, nested["medium"], f"{where}.interior")
    if "emitter" in nested:
        em = rd.props(nested["emitter"], f"{where}.emitter")
        if nested["emitter"].get("type") != "area":
            raise rd.fail(f"{where}.emitter", f"emitter {nested['emitter'].get('type')!r} on a shape (area)")
        explicit = "bsdf" in nested or ref is not None
        if explicit and ("Kt" in row or np.any(np.asarray(row.get("Kd", 0.0)) > 0) or "Ks" in row):
            rd.unmappable(f"{where}.bsdf", "an emitter that also scatters (glasspt's emitters are black)",
                          "the bsdf is dropped")
        row = {"emission": _colour(em, "radiance", 1.0)}
    name = f"shape{len(data['shapes'])}" if ref is None else re.sub(r"[^A-Za-z0-9_-]", "_", ref.get("id", ""))
    if name in data["materials"] and data["materials"][name] != row:
        name = f"{name}_shape{len(data['shapes'])}"
    data["materials"][name] = row
    m = p.get("to_world", np.eye(4))
    if kind == "sphere":
        lin = m[:3, :3]
        s = np.linalg.svd(lin, compute_uv=False)
        if not np.allclose(s, s[0], rtol=1e-6):
            raise rd.fail(f"{where}.to_world", "a sphere's transform must scale uniformly")
        center = m[:3, :3] @ np.asarray(p.get("center", np.zeros(3))) + m[:3, 3]
        shape = {"type": "sphere", "center": center.tolist(), "radius": float(p.get("radius", 1.0)) * float(s[0])}
    elif kind == "rectangle":
        lin, t = m[:3, :3], m[:3, 3]
        shape = {"type": "quad", "corner": (lin @ [-1.0, -1.0, 0.0] + t).tolist(),
                 "edge1": (lin @ [2.0, 0.0, 0.0]).tolist(), "edge2": (lin @ [0.0, 2.0, 0.0]).tolist()}
    elif kind in ("obj", "ply"):
        if "filename" not in p:
            raise rd.fail(f"{where}.filename", "missing")
        fname = Path(p["filename"])
        shape = {"type": "mesh", "file": str(fname if fname.is_absolute() else (folder / fname).resolve()),
                 "matrix": m.tolist(), "normals": "face" if p.get("face_normals", False) else "vertex",
                 "close_holes": "Kt" in row}  # an open opaque surface stays open, as Mitsuba draws it
        if p.get("flip_normals", False):
            rd.unmappable(f"{where}.flip_normals", "flipped normals (glasspt orients meshes outward)", "ignored")
    else:
        raise rd.fail(where, f"shape {kind!r} is not supported (sphere, rectangle, obj, ply)")
    data["shapes"].append({**shape, "material": name, "name": el.get("id") or where})


def _emitter(rd: _Reader, el: ET.Element, where: str, data: dict) -> None:
    p = rd.props(el, where)
    if el.get("type") == "constant":
        data["environment"] = {"radiance": _colour(p, "radiance", 1.0)}
        return
    rd.unmappable(where, f"emitter {el.get('type')!r} is not supported (area on a shape, constant)", "dropped")
