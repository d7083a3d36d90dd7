"""Plain data classes describing a loaded scene, in host (numpy) arrays.

Units and conventions:
- lengths are in scene units (whatever the file uses), angles in degrees in files;
- colours are linear RGB; ``Kt`` is the fraction of light left after one scene unit inside the
  medium (Beer's law), ``emission`` is radiance (W sr^-1 m^-2 per channel, unbounded);
- every normal stored here points out of its object; a triangle's geometric normal follows its
  winding, ``(v1 - v0) x (v2 - v0)``.

These arrays are turned into device arrays (:mod:`glasspt.core.arrays`) by
:mod:`glasspt.integrator.device_scene`. A material's fields, their shapes, defaults and ranges
are the rows of :data:`glasspt.core.fields.MATERIAL_TABLE` (``MATERIAL_FIELDS`` is there too).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MIS_MODES: tuple[str, ...] = ("power", "balance", "nee", "bsdf")
NDFS: tuple[str, ...] = ("phong", "beckmann", "ggx")
FRESNELS: tuple[str, ...] = ("schlick", "exact")  # render-wide: the dielectrics' Fresnel
MATERIAL_FRESNELS: tuple[str, ...] = ("schlick", "exact", "none")  # per material ("none": F = Ks, opaque only)
MATERIAL_MODELS: tuple[str, ...] = ("ndf", "fresnel")
"""A material's model choices (not parameters: strings, not differentiable)."""
MESH_BACKENDS: tuple[str, ...] = ("auto", "brute", "embree", "bvh")
LIGHT_SELECTIONS: tuple[str, ...] = ("power", "uniform")
SIDE_NORMALS: tuple[str, ...] = ("shading", "geometric")  # see glasspt.bsdf.BsdfConfig.side_normal
ENVIRONMENT_MATERIAL = "environment"
"""Name of the material row whose ``emission`` scales the environment map (its radiance scale,
a differentiable parameter ``environment.emission`` like any other)."""


@dataclass(frozen=True)
class Film:
    width: int
    height: int


@dataclass(frozen=True)
class Camera:
    """Pinhole camera, in one of two forms (the scene file's ``[camera]``, see
    :mod:`glasspt.scene.loader` and ``docs/camera.md``).

    Look-at (``calibrated`` False): ``eye``, ``target``, ``up`` (float32 (3,)) and ``fov``, the
    full vertical field of view in degrees, in (0, 180); square pixels, principal point at the
    film's centre, at any film size.

    Calibrated (``calibrated`` True, OpenCV's conventions): intrinsics ``fx``, ``fy``, ``cx``,
    ``cy`` in pixels of a ``width`` x ``height`` image (pixel centres at integer coordinates,
    (0, 0) the centre of the top-left pixel, x right, y down); ``pose`` the (4, 4) float64
    camera-to-world matrix whose columns are the camera's x (right), y (down), z (forward, the
    viewing direction) in world coordinates and its centre; ``dist`` Brown-Conrady ``[k1, k2,
    p1, p2, k3]`` (float64 (5,), zeros when the file gives none). ``width``/``height`` are always
    set for a calibrated camera (the file's, or the film's when it gives none); rendering at
    another size rescales the intrinsics (:func:`glasspt.scene.camera.intrinsics`).

    Both forms reduce to the same model (:mod:`glasspt.scene.camera`): intrinsics at a film
    size, a camera-to-world pose and distortion coefficients.
    """

    eye: np.ndarray | None = None  # (3,)
    target: np.ndarray | None = None  # (3,)
    up: np.ndarray | None = None  # (3,)
    fov: float | None = None
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    pose: np.ndarray | None = None  # (4, 4) camera-to-world, OpenCV camera axes
    dist: np.ndarray | None = None  # (5,) k1, k2, p1, p2, k3
    width: int | None = None  # the calibration's image size (calibrated cameras)
    height: int | None = None

    @property
    def calibrated(self) -> bool:
        return self.fx is not None


@dataclass(frozen=True)
class RenderSettings:
    spp: int = 16
    max_depth: int = 8
    seed: int = 0
    mis: str = "power"  # one of MIS_MODES
    rr_depth: int = 3  # Russian roulette starts after this many bounces
    ndf: str = "phong"  # one of NDFS
    fresnel: str = "schlick"  # one of FRESNELS
    mesh_backend: str = "auto"  # one of MESH_BACKENDS
    light_select: str = "power"  # one of LIGHT_SELECTIONS: how NEE chooses a light
    side_normal: str = "shading"  # one of SIDE_NORMALS: the normal that decides a surface's side


@dataclass
class Materials:
    """Material table; row ``i`` is the material named ``names[i]``. float32 arrays, one per row
    of :data:`glasspt.core.fields.MATERIAL_TABLE`, in its order (``tests/test_fields.py``)."""

    names: list[str]
    Kd: np.ndarray  # (M, 3)
    Ks: np.ndarray  # (M, 3)
    alpha: np.ndarray  # (M,) Phong exponent of the microfacet NDF
    Kt: np.ndarray  # (M, 3)
    ior: np.ndarray  # (M,)
    emission: np.ndarray  # (M, 3)
    # per-material models (names from NDFS / FRESNELS); empty: every material has the scene's
    ndf: list[str] = field(default_factory=list)
    fresnel: list[str] = field(default_factory=list)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def models(self, kind: str, default: str) -> str | tuple[str, ...]:
        """The ``kind`` ("ndf" or "fresnel") of every material: ``default`` when all have it,
        else the tuple of each material's (what :class:`glasspt.integrator.path.TraceConfig`
        takes)."""
        per = list(getattr(self, kind)) or [default] * len(self.names)
        return default if all(k == default for k in per) else tuple(per)


@dataclass
class Spheres:
    center: np.ndarray  # (S, 3) float32
    radius: np.ndarray  # (S,) float32
    material: np.ndarray  # (S,) int32


@dataclass
class Quads:
    """Parallelograms ``corner + a*edge1 + b*edge2`` for a, b in [0, 1]; normal edge1 x edge2."""

    corner: np.ndarray  # (Q, 3) float32
    edge1: np.ndarray  # (Q, 3) float32
    edge2: np.ndarray  # (Q, 3) float32
    material: np.ndarray  # (Q,) int32


@dataclass
class Triangles:
    """All mesh triangles of the scene, in world space."""

    vertices: np.ndarray  # (T, 3, 3) float32: triangle, corner, xyz
    normals: np.ndarray  # (T, 3, 3) float32: per-corner shading normals (unit, outward)
    material: np.ndarray  # (T,) int32
    smooth: np.ndarray  # (T,) bool: interpolate ``normals`` (True) or use the face normal


@dataclass
class MeshInfo:
    """What loading (and repairing) one mesh did, for reports and tests."""

    file: str
    triangles: int
    watertight: bool
    holes_filled: int
    had_vertex_normals: bool


@dataclass
class Environment:
    """An equirectangular environment map (a light at infinity; see :mod:`glasspt.lights.environment`).

    ``texture`` is radiance before the scale, which is the ``emission`` of material row
    ``material`` (named :data:`ENVIRONMENT_MATERIAL`). A constant sky is a constant texture."""

    texture: np.ndarray  # (H, 2H, 3) float32, >= 0, not all zero
    rotate: np.ndarray  # (3,) degrees, X then Y then Z: d_world = R d_map
    material: int
    file: str | None  # the EXR it was read from (None for a constant colour)


@dataclass
class Scene:
    path: Path | None
    film: Film
    camera: Camera
    settings: RenderSettings
    materials: Materials
    spheres: Spheres
    quads: Quads
    triangles: Triangles
    meshes: list[MeshInfo] = field(default_factory=list)
    environment: Environment | None = None
    notes: list[str] = field(default_factory=list)  # approximations made on import (glTF --approximate)

    @property
    def file_label(self) -> str:
        """The scene's file, as error messages name it (``"<scene>"`` for one built in memory)."""
        return str(self.path) if self.path is not None else "<scene>"

    def print_notes(self) -> None:
        """List on stderr the approximations this scene's import made (``--approximate``)."""
        for note in self.notes:
            print(f"glasspt: approximated: {note}", file=sys.stderr)
