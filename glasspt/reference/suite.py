"""The reference scenes, each rendered by glasspt and by Mitsuba 3 and compared tile by tile.

Every scene is the room of ``scenes/room.toml`` (diffuse walls, a sphere light of radiance 18)
with a floor that is a rough GGX conductor (Kd = 0, Ks = 1: F = 1 in both renderers) and a
diffuse table, plus the objects of the case. All of them use ``ndf = "ggx"`` and
``fresnel = "exact"``, the models Mitsuba has. Roughness is given as Mitsuba's GGX width
``a``; glasspt's exponent is ``alpha = 2 / a^2 - 2`` (:func:`phong_exponent`).

- ``room``: opaque only (a diffuse sphere, a rough conductor sphere);
- ``glass_rough``: a clear (Kt = 1) rough glass sphere, a = 0.2, ior 1.5;
- ``glass_tinted``: an absorbing tinted sphere, a = 0.08, ior 1.33, Kt (0.85, 0.35, 0.15);
- ``glass_near_smooth``: a = 0.01, ior 1.5, Kt (0.7, 0.8, 0.9);
- ``glass_smooth``: the same sphere at glasspt's smooth limit (alpha = 1e8, a = 1.4e-4)
  against Mitsuba's perfectly smooth ``dielectric``;
- ``bunny``: the Stanford bunny (69,674 triangles after repair, flat shaded) as rough glass,
  a = 0.1, ior 1.4, Kt (0.9, 0.5, 0.6).

:data:`MODEL_CASES` holds the scenes whose models differ on purpose: glasspt's Phong NDF and
Schlick Fresnel against Mitsuba's nearest, the same aligned, and the bunny with smooth shading
normals (the two renderers treat a shading normal that disagrees with the geometric one
differently).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..integrator.render import Renderer
from ..scene.loader import parse_scene
from ..scene.types import Scene
from .compare import Comparison, compare_replicates
from .mitsuba_render import MitsubaRender, Replicates, render_mitsuba

SCENES_DIR = Path(__file__).resolve().parents[2] / "scenes"
"""The repository's scene folder (the bunny's mesh); the suite runs from a source checkout."""


def phong_exponent(width: float) -> float:
    """glasspt's exponent whose Beckmann / GGX width is ``width`` (Mitsuba's ``alpha``)."""
    return 2.0 / (width * width) - 2.0


def _quad(name: str, corner, e1, e2, material: str) -> dict[str, Any]:
    return {"name": name, "type": "quad", "corner": corner, "edge1": e1, "edge2": e2, "material": material}


ROOM: dict[str, Any] = {
    "film": {"width": 64, "height": 64},
    "camera": {"eye": [0.0, 1.0, 3.4], "target": [0.0, 1.0, 0.0], "up": [0.0, 1.0, 0.0], "fov": 40.0},
    "render": {"max_depth": 12, "ndf": "ggx", "fresnel": "exact"},
    "materials": {
        "white": {"Kd": 0.75},
        "red": {"Kd": [0.75, 0.10, 0.10]},
        "green": {"Kd": [0.12, 0.60, 0.12]},
        "floor": {"Ks": 1.0, "alpha": phong_exponent(0.2)},
        "table": {"Kd": [0.5, 0.45, 0.4]},
        "light": {"emission": 18.0},
    },
    "shapes": [
        _quad("floor", [-1.0, 0.0, -1.0], [0.0, 0.0, 2.0], [2.0, 0.0, 0.0], "floor"),
        _quad("ceiling", [-1.0, 2.0, -1.0], [2.0, 0.0, 0.0], [0.0, 0.0, 2.0], "white"),
        _quad("back wall", [-1.0, 0.0, -1.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0], "white"),
        _quad("left wall", [-1.0, 0.0, -1.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0], "red"),
        _quad("right wall", [1.0, 0.0, -1.0], [0.0, 0.0, 2.0], [0.0, 2.0, 0.0], "green"),
        {"name": "light", "type": "sphere", "center": [0.0, 1.65, -0.1], "radius": 0.2, "material": "light"},
        {"name": "table top", "type": "box", "min": [-0.85, 0.30, -0.85], "max": [0.85, 0.35, 0.15],
         "material": "table"},
    ],
}


def _glass_sphere(material: dict[str, Any]) -> dict[str, Any]:
    mats = {"glass": {"Kd": 0.0, "Ks": 1.0, **material}}
    shapes = [{"name": "glass sphere", "type": "sphere", "center": [0.0, 0.65, -0.3], "radius": 0.3,
               "material": "glass"}]
    return {"materials": mats, "shapes": shapes, "camera": CLOSE_UP}


_SMOOTH_GLASS = {"ior": 1.5, "Kt": [0.7, 0.8, 0.9]}

CLOSE_UP = {"eye": [0.0, 0.85, 1.5], "target": [0.0, 0.62, -0.3], "up": [0.0, 1.0, 0.0], "fov": 30.0}
"""The glass scenes' camera: the sphere fills about half the frame, so most tiles test light
that went through glass (the room's camera sees it as a 14-pixel disc at 64x64)."""


@dataclass(frozen=True)
class ReferenceCase:
    """One reference scene: what it adds to the room and how Mitsuba should read it."""

    name: str
    description: str
    materials: dict[str, dict] = field(default_factory=dict)
    shapes: list[dict] = field(default_factory=list)
    max_depth: int = 12
    smooth_dielectric: bool = False  # Mitsuba renders every dielectric as a smooth `dielectric`
    render: dict[str, Any] = field(default_factory=dict)  # glasspt [render] overrides (ndf, fresnel)
    aligned: bool = True  # False: Mitsuba renders its nearest models (see mitsuba_scene_dict)
    camera: dict[str, Any] | None = None  # default: the room's camera

    def scene_data(self) -> dict[str, Any]:
        d = copy.deepcopy(ROOM)
        d["materials"].update(copy.deepcopy(self.materials))
        d["shapes"] += copy.deepcopy(self.shapes)
        d["render"]["max_depth"] = self.max_depth
        d["render"].update(self.render)
        if self.camera is not None:
            d["camera"] = dict(self.camera)
        return d

    def scene(self) -> Scene:
        return parse_scene(self.scene_data(), SCENES_DIR / f"reference_{self.name}.toml")


CASES: dict[str, ReferenceCase] = {
    c.name: c
    for c in [
        ReferenceCase(
            "room", "opaque room: diffuse walls, rough GGX conductor floor and sphere, diffuse sphere",
            materials={"blue_diffuse": {"Kd": [0.15, 0.25, 0.70]},
                       "conductor": {"Ks": 1.0, "alpha": phong_exponent(0.3)}},
            shapes=[{"name": "diffuse sphere", "type": "sphere", "center": [-0.5, 0.2, 0.4], "radius": 0.2,
                     "material": "blue_diffuse"},
                    {"name": "conductor sphere", "type": "sphere", "center": [0.5, 0.2, 0.4], "radius": 0.2,
                     "material": "conductor"}],
            max_depth=8,
        ),
        ReferenceCase("glass_rough", "clear rough glass sphere (a = 0.2, ior 1.5, Kt = 1)",
                      **_glass_sphere({"alpha": phong_exponent(0.2), "ior": 1.5, "Kt": 1.0})),
        ReferenceCase("glass_tinted", "absorbing tinted sphere (a = 0.08, ior 1.33, Kt (0.85, 0.35, 0.15))",
                      **_glass_sphere({"alpha": phong_exponent(0.08), "ior": 1.33, "Kt": [0.85, 0.35, 0.15]})),
        ReferenceCase("glass_near_smooth", "near-smooth glass sphere (a = 0.01, ior 1.5, Kt (0.7, 0.8, 0.9))",
                      **_glass_sphere({"alpha": phong_exponent(0.01), **_SMOOTH_GLASS})),
        ReferenceCase("glass_smooth", "glasspt's smooth limit (alpha = 1e8) against Mitsuba's smooth dielectric",
                      **_glass_sphere({"alpha": 1e8, **_SMOOTH_GLASS}), smooth_dielectric=True),
    ]
}

BUNNY_CAMERA = {"eye": [0.0, 0.8, 1.6], "target": [0.0, 0.6, -0.3], "up": [0.0, 1.0, 0.0], "fov": 32.0}


def _bunny(normals: str) -> dict[str, Any]:
    mats = {"glass": {"Kd": 0.0, "Ks": 1.0, "alpha": phong_exponent(0.1), "ior": 1.4, "Kt": [0.9, 0.5, 0.6]}}
    shapes = [{"name": "bunny", "type": "mesh", "file": "stanford-bunny.obj", "material": "glass", "scale": 5.2,
               "translate": [0.1, 0.1785, -0.3], "normals": normals}]
    return {"materials": mats, "shapes": shapes, "camera": BUNNY_CAMERA}


CASES["mixed_models"] = ReferenceCase(
    "mixed_models", "per-material models: a GGX conductor floor with no Fresnel (a = 0.1, F = 1 x 0.7) and "
    "Beckmann rough glass (a = 0.15, ior 1.45, Kt (0.8, 0.6, 0.5)) among diffuse walls",
    materials={"floor": {"Ks": 0.7, "alpha": phong_exponent(0.1), "ndf": "ggx", "fresnel": "none"},
               "glass": {"Kd": 0.0, "Ks": 1.0, "alpha": phong_exponent(0.15), "ior": 1.45, "Kt": [0.8, 0.6, 0.5],
                         "ndf": "beckmann"}},
    shapes=[{"name": "glass sphere", "type": "sphere", "center": [0.0, 0.65, -0.3], "radius": 0.3,
             "material": "glass"}],
    camera={"eye": [0.0, 1.0, 1.9], "target": [0.0, 0.45, -0.3], "up": [0.0, 1.0, 0.0], "fov": 40.0},
)
CASES["bunny"] = ReferenceCase("bunny", "glass bunny mesh, flat shaded (a = 0.1, ior 1.4, Kt (0.9, 0.5, 0.6))",
                               **_bunny("face"))
CASES["bunny_smooth_normals"] = ReferenceCase(
    "bunny_smooth_normals", "the same bunny smooth shaded (vertex normals; the side of the surface from the "
    "shading normal in both renderers)", **_bunny("vertex"))

_ROUGH = CASES["glass_rough"]
MODEL_CASES: dict[str, ReferenceCase] = {
    c.name: c
    for c in [
        ReferenceCase("glass_rough_phong_schlick",
                      "glass_rough with glasspt's defaults (Phong NDF, Schlick Fresnel) against Mitsuba's "
                      "Beckmann of the same width with exact Fresnel",
                      _ROUGH.materials, _ROUGH.shapes, render={"ndf": "phong", "fresnel": "schlick"},
                      aligned=False, camera=CLOSE_UP),
        ReferenceCase("glass_rough_phong_exact", "the same with glasspt's exact Fresnel: Phong against Beckmann only",
                      _ROUGH.materials, _ROUGH.shapes, render={"ndf": "phong", "fresnel": "exact"}, aligned=False,
                      camera=CLOSE_UP),
        ReferenceCase("bunny_smooth_normals_geometric_side", "the smooth-shaded bunny with glasspt's other side "
                      "rule (side_normal = \"geometric\": the side from the geometric normal, directions on the "
                      "wrong geometric side dropped) against Mitsuba's (the shading normal)", **_bunny("vertex"),
                      render={"side_normal": "geometric"}),
        ReferenceCase("glass_rough_beckmann", "the same, aligned: Beckmann and exact Fresnel in both",
                      _ROUGH.materials, _ROUGH.shapes, render={"ndf": "beckmann", "fresnel": "exact"},
                      camera=CLOSE_UP),
    ]
}
"""Modelling differences: glasspt's Phong NDF and Schlick Fresnel against Mitsuba's nearest
models, and the same scene with the models aligned."""

ALL_CASES: dict[str, ReferenceCase] = {**CASES, **MODEL_CASES}


@dataclass
class GlassptRender(Replicates):
    """glasspt's replicates (compilation excluded from the times, reported as ``compile_s``)."""

    compile_s: float = 0.0


def render_glasspt(scene: Scene, spp: int, replicates: int, *, width: int | None = None,
                   height: int | None = None, max_depth: int | None = None, first_seed: int = 0) -> GlassptRender:
    """``replicates`` glasspt renders of ``scene`` with seeds ``first_seed``, ``first_seed + 1``, ..."""
    r = Renderer(scene, width=width, height=height, max_depth=max_depth)
    imgs, secs, comp = [], [], 0.0
    for k in range(replicates):
        t0 = time.perf_counter()
        img, st = r.render(spp, first_seed + k)
        imgs.append(img)
        comp += st.compile_s
        secs.append(time.perf_counter() - t0 - st.compile_s)
    return GlassptRender(np.stack(imgs), spp, secs, comp)


@dataclass
class CaseResult:
    case: ReferenceCase
    glasspt: GlassptRender
    mitsuba: MitsubaRender
    comparison: Comparison

    def summary(self) -> dict:
        g, m = self.glasspt, self.mitsuba
        k, h, w, _ = g.images.shape
        return {
            "case": self.case.name,
            "description": self.case.description,
            "size": [w, h],
            "spp_per_replicate": g.spp,
            "replicates": [k, m.images.shape[0]],
            "max_depth": self.case.max_depth,
            "mitsuba_variant": m.variant,
            **self.comparison.summary(),
        }


def run_case(case: ReferenceCase | str, *, size: int = 64, spp: int = 16, replicates: int = 16,
             variant: str = "scalar_rgb", tile: int = 8, family_alpha: float = 0.01) -> CaseResult:
    """Render ``case`` at ``size`` x ``size`` in both renderers (``replicates`` independent images
    of ``spp`` samples per pixel each) and compare them (:func:`compare_replicates`)."""
    if isinstance(case, str):
        case = ALL_CASES[case]
    scene = case.scene()
    g = render_glasspt(scene, spp, replicates, width=size, height=size)
    # Mitsuba's seeds are its own; offset them anyway so that no one mistakes them for glasspt's.
    m = render_mitsuba(scene, spp, replicates, variant=variant, width=size, height=size,
                       aligned=case.aligned, smooth_dielectric=case.smooth_dielectric, first_seed=1000)
    return CaseResult(case, g, m, compare_replicates(g.images, m.images, tile, family_alpha))
