"""A scene as device arrays: builds the :mod:`glasspt.core.arrays` types (the material table,
what gets differentiated, and the geometry) from a :class:`glasspt.scene.Scene`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..core.arrays import DeviceEnvironment, DeviceGeometry, DeviceMaterials
from ..core.fields import MATERIAL_FIELDS
from ..lights.environment import build_environment
from ..scene.meshes import rotation_matrix
from ..scene.types import Materials, Scene


def device_materials(materials: Materials) -> DeviceMaterials:
    """The material table as float32 device arrays, field by field (MATERIAL_FIELDS)."""
    return DeviceMaterials(**{name: jnp.asarray(getattr(materials, name), jnp.float32) for name in MATERIAL_FIELDS})


def device_geometry(scene: Scene) -> DeviceGeometry:
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    i = lambda a: jnp.asarray(a, jnp.int32)  # noqa: E731
    s, q, t = scene.spheres, scene.quads, scene.triangles
    return DeviceGeometry(
        f(s.center).reshape(-1, 3), f(s.radius).reshape(-1), i(s.material).reshape(-1),
        f(q.corner).reshape(-1, 3), f(q.edge1).reshape(-1, 3), f(q.edge2).reshape(-1, 3),
        i(q.material).reshape(-1),
        f(t.vertices).reshape(-1, 3, 3), f(t.normals).reshape(-1, 3, 3), i(t.material).reshape(-1),
        jnp.asarray(t.smooth, bool).reshape(-1),
        i(emissive_triangles(scene)), _device_environment(scene),
    )


def emissive_triangles(scene: Scene) -> np.ndarray:
    """(NT,) int64 indices of the triangles that join the light: an emitting material (some
    emission channel > 0) and a positive float32 area."""
    t, em = scene.triangles, scene.materials.emission
    if len(t.material) == 0 or len(em) == 0:
        return np.zeros(0, np.int64)
    v = t.vertices.astype(np.float32)
    area2 = np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    return np.nonzero((np.max(em, axis=1)[t.material] > 0) & (area2 > 0))[0]


def scene_bounding_radius(scene: Scene) -> float:
    """Radius of a sphere around every shape (centred on their bounding box), scene units."""
    lo, hi = [], []
    s, q, t = scene.spheres, scene.quads, scene.triangles
    if len(s.radius):
        lo.append((s.center - s.radius[:, None]).min(0))
        hi.append((s.center + s.radius[:, None]).max(0))
    if len(q.corner):
        pts = np.concatenate([q.corner, q.corner + q.edge1, q.corner + q.edge2, q.corner + q.edge1 + q.edge2])
        lo.append(pts.min(0))
        hi.append(pts.max(0))
    if len(t.vertices):
        lo.append(t.vertices.reshape(-1, 3).min(0))
        hi.append(t.vertices.reshape(-1, 3).max(0))
    if not lo:
        return 1.0
    a, b = np.min(lo, axis=0), np.max(hi, axis=0)
    return max(float(0.5 * np.linalg.norm(b.astype(np.float64) - a)), 1e-6)


def _device_environment(scene: Scene) -> DeviceEnvironment | None:
    e = scene.environment
    if e is None:
        return None
    return build_environment(e.texture, rotation_matrix(e.rotate), e.material, scene_bounding_radius(scene))
