"""A scene as device arrays: the material table (what gets differentiated) and the geometry.

The two are separate pytrees so that a render can be differentiated in the materials while the
geometry stays a constant argument.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from ..scene.types import Materials, Scene


class DeviceMaterials(NamedTuple):
    """Material table on the device; row i is material i. Units as in :mod:`glasspt.scene.types`."""

    Kd: Array  # (M, 3)
    Ks: Array  # (M, 3)
    alpha: Array  # (M,)
    Kt: Array  # (M, 3)
    ior: Array  # (M,)
    emission: Array  # (M, 3)


class DeviceGeometry(NamedTuple):
    sphere_center: Array  # (S, 3)
    sphere_radius: Array  # (S,)
    sphere_material: Array  # (S,) int32
    quad_corner: Array  # (Q, 3)
    quad_edge1: Array  # (Q, 3)
    quad_edge2: Array  # (Q, 3)
    quad_material: Array  # (Q,) int32
    tri_vertices: Array  # (T, 3, 3)
    tri_normals: Array  # (T, 3, 3)
    tri_material: Array  # (T,) int32
    tri_smooth: Array  # (T,) bool


def device_materials(materials: Materials) -> DeviceMaterials:
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return DeviceMaterials(
        f(materials.Kd), f(materials.Ks), f(materials.alpha), f(materials.Kt), f(materials.ior),
        f(materials.emission),
    )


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
    )
