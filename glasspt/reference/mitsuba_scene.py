"""A glasspt :class:`~glasspt.scene.types.Scene` rebuilt as a Mitsuba 3 scene (its dict API).

The translation states glasspt's model in Mitsuba's terms; wherever the two cannot describe the
same physics it raises :class:`ReferenceError_` naming the scene file and the field, rather
than approximating.

- Camera: ``perspective`` with ``fov_axis = "y"`` (glasspt's ``fov`` is the full vertical
  angle), ``look_at(eye, target, up)``; ``hdrfilm`` of the render's size with a ``box`` filter
  (glasspt jitters uniformly inside the pixel). A calibrated camera (intrinsics at the render's
  size) needs ``fx = fy`` and no distortion: ``fov = 2 atan((H / 2) / fy)``, Mitsuba's
  ``principal_point_offset_x = 0.5 - (cx + 0.5) / W`` and ``_y = 0.5 - (cy + 0.5) / H`` (film
  fractions: Mitsuba traces the centred camera's ray at film position ``s + offset``), and
  ``to_world`` the pose with the camera's x and y negated (Mitsuba's camera looks along +z with
  x left and y up; OpenCV's has x right, y down). ``aligned=False`` drops distortion and takes
  ``fy`` for both focal lengths.
- Opaque surfaces are two-sided in glasspt (the lobe frame is flipped to the viewer's side), so
  every opaque BSDF is wrapped in ``twosided``. ``Kd`` alone is ``diffuse`` (both are Kd / pi).
  ``Ks = 1`` with ``Kd = 0``, or any ``Ks`` with ``Kd = 0`` and ``fresnel = "none"``, is a
  ``roughconductor`` with ``material = "none"`` and ``specular_reflectance = Ks`` (F = 1 times
  Ks): glasspt's Schlick term with F0 = 1 is exactly 1 too. Other opaque mixes (Lambert plus a Schlick lobe of
  F0 < 1) have no Mitsuba equivalent and are refused (``aligned=False``: a ``roughplastic``
  whose coat reflects mean(Ks) at normal incidence, close enough to time, not to compare).
- Dielectrics (any ``Kt > 0``) are ``roughdielectric`` (``dielectric`` with ``smooth=True``),
  ``int_ior = ior``, ``ext_ior = 1`` exactly (Mitsuba's default outside is air, 1.000277),
  ``specular_reflectance = Ks`` (glasspt's reflection is Ks * F), with an interior
  ``homogeneous`` medium of ``albedo = 0`` and ``sigma_t = -log(Kt)`` per scene unit: Beer's
  law exp(-sigma_t t) is glasspt's exp(t log Kt). A dielectric must have ``Kd = 0``.
- Roughness: glasspt's Beckmann / GGX width is ``a = sqrt(2 / (alpha + 2))`` (see
  :mod:`glasspt.bsdf.ndf`); Mitsuba's ``alpha`` is that width. Phong has no Mitsuba
  counterpart, and Mitsuba's dielectric Fresnel is the exact one: each material's model (its
  own ``ndf`` / ``fresnel``, or the render's) must be ``ggx`` or ``beckmann`` and, for a
  dielectric, ``exact``. ``aligned=False`` translates a
  Phong / Schlick scene anyway (as Beckmann of the same width, exact Fresnel), to measure what
  those modelling differences do.
- Emitters: a material with ``emission > 0`` is an ``area`` emitter of that radiance on a
  black ``diffuse`` (glasspt lights reflect nothing). Mitsuba's area emitter is one-sided
  (outward); glasspt's sphere lights are two-sided, which differs only when a light is seen
  from inside.
- Environment: a constant sky is a ``constant`` emitter (its radiance times the scale); an
  environment map is refused.
- Depth: glasspt's ``max_depth`` counts scattering events, Mitsuba's counts path segments, so
  Mitsuba gets ``max_depth + 1`` (and ``rr_depth + 1``). Medium interactions end the path
  (albedo 0) and so never use up depth.
- Geometry: spheres are Mitsuba ``sphere`` shapes; quads and mesh triangles become Mitsuba
  meshes (one per material and kind) built from glasspt's own world-space triangles, after
  glasspt's repair, with glasspt's per-corner shading normals when the triangles are smooth.

The dict holds live Mitsuba objects (meshes), so build it after :func:`~glasspt.reference.
mitsuba_render.use_variant`, in the same variant it is rendered with.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from ..errors import GlassptError
from ..scene.camera import camera_to_world, distortion, intrinsics
from ..scene.types import Scene

#: Mitsuba's name of each glasspt NDF that it offers.
MITSUBA_NDF = {"ggx": "ggx", "beckmann": "beckmann"}


class ReferenceError_(GlassptError):
    """The scene uses a model with no Mitsuba equivalent: names the scene file and the field."""

    def __init__(self, file: str, field: str, message: str):
        self.file, self.field, self.message = str(file), field, message
        super().__init__(f"{self.file}: {field}: {message}")


class MitsubaSensor(NamedTuple):
    """A glasspt camera as Mitsuba's ``perspective`` sensor (``fov_axis = "y"``)."""

    fov: float  # full vertical field of view, degrees
    offset_x: float  # principal_point_offset_x (film fraction; 0 for a centred camera)
    offset_y: float
    look_at: tuple[list[float], list[float], list[float]] | None  # (origin, target, up), look-at cameras
    to_world: np.ndarray  # (4, 4) Mitsuba's camera-to-world (x left, y up, z forward)

    def offsets(self) -> dict[str, float]:
        """The principal point offsets as sensor properties, none when both are 0."""
        if self.offset_x == 0 and self.offset_y == 0:
            return {}
        return {"principal_point_offset_x": self.offset_x, "principal_point_offset_y": self.offset_y}


def mitsuba_sensor(scene: Scene, width: int, height: int, aligned: bool = True) -> MitsubaSensor:
    """The perspective sensor of ``scene``'s camera on a ``width`` x ``height`` film (module
    doc). Raises :class:`ReferenceError_` for a camera Mitsuba's sensor cannot express: focal
    lengths that differ, or lens distortion (``aligned=False``: fy for both, no distortion)."""
    cam = scene.camera
    file = scene.file_label
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])  # OpenCV's camera axes -> Mitsuba's
    if not cam.calibrated:
        assert cam.fov is not None and cam.eye is not None and cam.target is not None and cam.up is not None
        look = ([float(x) for x in cam.eye], [float(x) for x in cam.target], [float(x) for x in cam.up])
        return MitsubaSensor(float(cam.fov), 0.0, 0.0, look, camera_to_world(cam) @ flip)
    fx, fy, cx, cy = intrinsics(cam, width, height)
    if aligned and np.any(distortion(cam) != 0):
        raise ReferenceError_(file, "camera.dist", "Mitsuba's perspective sensor has no lens distortion")
    if aligned and abs(fx - fy) > 1e-9 * max(fx, fy):
        raise ReferenceError_(file, "camera.fy", f"Mitsuba's perspective sensor has square pixels "
                              f"(fx = {fx:g}, fy = {fy:g} on a {width}x{height} film)")
    fov = math.degrees(2.0 * math.atan((height / 2.0) / fy))
    return MitsubaSensor(fov, 0.5 - (cx + 0.5) / width, 0.5 - (cy + 0.5) / height, None,
                         camera_to_world(cam) @ flip)


def mitsuba_width(alpha: float) -> float:
    """Mitsuba's microfacet ``alpha`` (the Beckmann / GGX width) for glasspt's exponent."""
    return math.sqrt(2.0 / (float(alpha) + 2.0))


def _rgb(c: np.ndarray) -> dict[str, Any]:
    return {"type": "rgb", "value": [float(x) for x in c]}


def mitsuba_environment(scene: Scene) -> dict[str, Any] | None:
    """The Mitsuba emitter of ``scene``'s environment: a ``constant`` emitter of the sky's
    radiance times its scale for a constant sky, None without one. An environment map (a
    texture that is not constant) is refused: its orientation has not been matched to
    Mitsuba's ``envmap`` and checked by a comparison."""
    env = scene.environment
    if env is None:
        return None
    texture = np.asarray(env.texture, np.float64)
    if not np.all(texture == texture[0, 0]):
        raise ReferenceError_(scene.file_label, "environment.file", "an environment map has no Mitsuba "
                              "translation here (a constant sky, environment.radiance, has)")
    return {"type": "constant", "radiance": _rgb(texture[0, 0] * scene.materials.emission[env.material])}


def _medium(kt: np.ndarray) -> dict[str, Any] | None:
    """Homogeneous absorbing medium whose transmittance after one scene unit is ``kt`` (3,);
    None for Kt = 1 (nothing absorbed)."""
    sigma = -np.log(np.asarray(kt, np.float64))
    top = float(sigma.max())
    if top <= 0:
        return None
    # Mitsuba's rgb refuses values above 1 as a medium's sigma_t: store sigma / top, scale top.
    return {"type": "homogeneous", "albedo": 0.0, "sigma_t": _rgb(sigma / top), "scale": top}


def _material(scene: Scene, i: int, aligned: bool, smooth: bool) -> tuple[dict, dict | None, dict | None]:
    """(bsdf, interior medium or None, area emitter or None) of material ``i``."""
    m = scene.materials
    name = m.names[i]
    file = scene.file_label
    field = f"materials.{name}"
    kd, ks, kt, em = m.Kd[i], m.Ks[i], m.Kt[i], m.emission[i]
    alpha = float(m.alpha[i])
    width = mitsuba_width(alpha)

    st = scene.settings
    own_ndf = m.ndf[i] if m.ndf else st.ndf
    own_fresnel = m.fresnel[i] if m.fresnel else st.fresnel

    def ndf() -> str:
        """Mitsuba's NDF; checked only for materials that have a microfacet lobe."""
        where = f"{field}.ndf" if m.ndf and own_ndf != st.ndf else "render.ndf"
        if aligned and own_ndf not in MITSUBA_NDF:
            raise ReferenceError_(file, where, f"Mitsuba has no {own_ndf!r} NDF (use ggx or beckmann)")
        return MITSUBA_NDF.get(own_ndf, "beckmann")  # Phong -> Beckmann of the same width

    if np.max(em) > 0:
        if np.max(kd) > 0 or np.max(ks) > 0 or np.max(kt) > 0:
            raise ReferenceError_(file, field, "an emitter that also scatters has no Mitsuba equivalent here")
        return {"type": "diffuse", "reflectance": 0.0}, None, {"type": "area", "radiance": _rgb(em)}

    if np.max(kt) > 0:
        if np.max(kd) > 0:
            raise ReferenceError_(file, f"{field}.Kd", "a dielectric with a diffuse lobe has no Mitsuba equivalent")
        if np.min(kt) <= 0:
            raise ReferenceError_(file, f"{field}.Kt", "a Kt channel of 0 would need an infinite sigma_t")
        ior = float(m.ior[i])
        if aligned and own_fresnel != "exact":
            where = f"{field}.fresnel" if m.fresnel and own_fresnel != st.fresnel else "render.fresnel"
            raise ReferenceError_(file, where, f"Mitsuba's dielectrics use the exact Fresnel term, not {own_fresnel!r}")
        if smooth:
            bsdf = {"type": "dielectric", "int_ior": ior, "ext_ior": 1.0, "specular_reflectance": _rgb(ks)}
        else:
            bsdf = {"type": "roughdielectric", "distribution": ndf(), "alpha": width,
                    "int_ior": ior, "ext_ior": 1.0, "specular_reflectance": _rgb(ks)}
        return bsdf, _medium(kt), None

    if np.max(ks) == 0:
        return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": _rgb(kd)}}, None, None
    if np.max(kd) == 0 and (np.all(ks == 1.0) or own_fresnel == "none"):
        # F = 1 scaled by Ks: glasspt's Schlick with F0 = 1 is 1 at every angle, and "none" is Ks
        cond = {"type": "roughconductor", "material": "none", "distribution": ndf(), "alpha": width,
                "specular_reflectance": _rgb(ks)}
        return {"type": "twosided", "bsdf": cond}, None, None
    if not aligned:
        # Nearest Mitsuba model, for timings only: a diffuse base under a rough dielectric coat
        # whose normal-incidence reflectance is mean(Ks).
        r0 = float(np.sqrt(np.clip(np.mean(ks), 0.0, 0.99)))
        coat = {"type": "roughplastic", "distribution": ndf(), "alpha": width, "int_ior": (1 + r0) / (1 - r0),
                "ext_ior": 1.0, "diffuse_reflectance": _rgb(kd), "nonlinear": False}
        return {"type": "twosided", "bsdf": coat}, None, None
    raise ReferenceError_(
        file, field,
        "Lambert plus a Schlick lobe with F0 = Ks < 1 has no Mitsuba equivalent "
        "(use Kd alone, or Kd = 0 and Ks = 1 for a rough conductor)",
    )


def _mesh(mi, name: str, vertices: np.ndarray, normals: np.ndarray | None, props: dict):
    """A Mitsuba mesh of (T, 3, 3) world-space triangles, corners unshared so that each corner
    keeps glasspt's own shading normal."""
    t = vertices.shape[0]
    p = mi.Properties()
    for k, v in props.items():
        p[k] = v
    mesh = mi.Mesh(name, 3 * t, t, p, has_vertex_normals=normals is not None)
    params = mi.traverse(mesh)
    params["vertex_positions"] = np.ascontiguousarray(vertices, np.float32).ravel()
    params["faces"] = np.arange(3 * t, dtype=np.uint32)
    if normals is not None:
        params["vertex_normals"] = np.ascontiguousarray(normals, np.float32).ravel()
    params.update()
    return mesh


def triangle_groups(scene: Scene) -> list[tuple[str, int, np.ndarray, np.ndarray | None]]:
    """The scene's quads and mesh triangles as Mitsuba meshes: (name, material, (T, 3, 3)
    world-space triangles, (T, 3, 3) per-corner normals or None for flat shading), one per
    material and kind (quads, smooth triangles, flat triangles)."""
    out: list[tuple[str, int, np.ndarray, np.ndarray | None]] = []
    q = scene.quads
    for mat in np.unique(q.material):
        sel = q.material == mat
        c, e1, e2 = q.corner[sel], q.edge1[sel], q.edge2[sel]
        # Two triangles per quad, wound so that their normal is edge1 x edge2, like the quad's.
        a = np.stack([c, c + e1, c + e1 + e2], axis=1)
        b = np.stack([c, c + e1 + e2, c + e2], axis=1)
        out.append((f"quads_{int(mat)}", int(mat), np.concatenate([a, b], axis=0), None))
    tr = scene.triangles
    for mat in np.unique(tr.material):
        for smooth in (True, False):
            sel = (tr.material == mat) & (tr.smooth == smooth)
            if np.any(sel):
                out.append((f"mesh_{int(mat)}_{'smooth' if smooth else 'flat'}", int(mat), tr.vertices[sel],
                            tr.normals[sel] if smooth else None))
    return out


def mitsuba_scene_dict(
    scene: Scene,
    *,
    width: int | None = None,
    height: int | None = None,
    max_depth: int | None = None,
    aligned: bool = True,
    smooth_dielectric: bool = False,
) -> dict[str, Any]:
    """The Mitsuba scene dict (``mi.load_dict(d, optimize=False)``) equivalent to ``scene``.

    ``width``/``height``/``max_depth`` override the scene's film and depth (glasspt's meaning:
    scattering events). ``aligned=False`` accepts Phong / Schlick scenes (see the module doc).
    ``smooth_dielectric`` makes every dielectric Mitsuba's perfectly smooth ``dielectric``, to
    compare against glasspt's smooth limit (a very large ``alpha``).
    Requires a Mitsuba variant to be set (:func:`glasspt.reference.mitsuba_render.use_variant`).
    """
    import mitsuba as mi

    w = int(width or scene.film.width)
    h = int(height or scene.film.height)
    depth = int(scene.settings.max_depth if max_depth is None else max_depth)
    sensor = mitsuba_sensor(scene, w, h, aligned)
    if sensor.look_at is not None:
        origin, target, up = sensor.look_at
        to_world = mi.ScalarTransform4f().look_at(origin=origin, target=target, up=up)
    else:
        to_world = mi.ScalarTransform4f(sensor.to_world.tolist())
    d: dict[str, Any] = {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": depth + 1, "rr_depth": scene.settings.rr_depth + 1,
                       "hide_emitters": False},
        "sensor": {
            "type": "perspective",
            "fov": sensor.fov,
            "fov_axis": "y",
            **sensor.offsets(),
            "to_world": to_world,
            "film": {"type": "hdrfilm", "width": w, "height": h, "pixel_format": "rgb",
                     "component_format": "float32", "rfilter": {"type": "box"}},
            "sampler": {"type": "independent"},
        },
    }
    n_mat = len(scene.materials.names)
    mats = [_material(scene, i, aligned, smooth_dielectric) for i in range(n_mat)]

    def shape_props(i: int) -> dict[str, Any]:
        bsdf, medium, emitter = mats[i]
        props: dict[str, Any] = {"bsdf": bsdf}
        if medium is not None:
            props["interior"] = medium
        if emitter is not None:
            props["emitter"] = emitter
        return props

    def loaded(props: dict[str, Any]) -> dict[str, Any]:
        return {k: mi.load_dict(v) for k, v in props.items()}

    sp = scene.spheres
    for k in range(len(sp.radius)):
        d[f"sphere_{k}"] = {"type": "sphere", "center": [float(x) for x in sp.center[k]],
                            "radius": float(sp.radius[k]), **shape_props(int(sp.material[k]))}

    for key, mat, tris, normals in triangle_groups(scene):
        d[key] = _mesh(mi, key, tris, normals, loaded(shape_props(mat)))
    environment = mitsuba_environment(scene)
    if environment is not None:
        d["environment"] = environment
    return d
