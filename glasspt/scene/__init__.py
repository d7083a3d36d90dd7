"""Scene description: data classes (:mod:`.types`), the TOML loader (:mod:`.loader`) and mesh
loading / repair (:mod:`.meshes`)."""

from ..core.fields import COLOUR_FIELDS, MATERIAL_FIELDS, SCALAR_FIELDS
from .loader import load_camera, load_scene, parse_scene
from .meshes import load_mesh, rotation_matrix
from .types import (
    FRESNELS,
    MESH_BACKENDS,
    MIS_MODES,
    NDFS,
    Camera,
    Film,
    Materials,
    MeshInfo,
    Quads,
    RenderSettings,
    Scene,
    Spheres,
    Triangles,
)

__all__ = [
    "COLOUR_FIELDS",
    "FRESNELS",
    "MATERIAL_FIELDS",
    "MESH_BACKENDS",
    "MIS_MODES",
    "NDFS",
    "SCALAR_FIELDS",
    "Camera",
    "Film",
    "Materials",
    "MeshInfo",
    "Quads",
    "RenderSettings",
    "Scene",
    "Spheres",
    "Triangles",
    "load_camera",
    "load_mesh",
    "load_scene",
    "parse_scene",
    "rotation_matrix",
]
