"""A scene as device arrays: the material table (what gets differentiated) and the geometry.

The two are separate pytrees so that a render can be differentiated in the materials while the
geometry stays a constant argument. The geometry also carries what light sampling needs beyond
the shapes: the emissive triangles' indices and the environment map's sampling tables (None
without one, so scenes without a sky compile no sky code).

Only the types live here; :mod:`glasspt.integrator.device_scene` builds them from a
:class:`glasspt.scene.Scene`, and :func:`glasspt.lights.environment.build_environment` builds
the environment's tables (its conventions are documented there).
"""

from __future__ import annotations

from typing import NamedTuple

from jax import Array
from jaxtyping import Float, Int

__all__ = ["DeviceEnvironment", "DeviceGeometry", "DeviceMaterials"]


class DeviceMaterials(NamedTuple):
    """Material table on the device; row i is material i. Units as in :mod:`glasspt.scene.types`;
    one array per field of :data:`glasspt.core.fields.MATERIAL_TABLE`, in its order."""

    Kd: Array  # (M, 3)
    Ks: Array  # (M, 3)
    alpha: Array  # (M,)
    Kt: Array  # (M, 3)
    ior: Array  # (M,)
    emission: Array  # (M, 3)


class DeviceEnvironment(NamedTuple):
    """The environment light on the device (float32; H rows, W = 2H columns)."""

    texture: Float[Array, "H W 3"]  # radiance per texel, before the scale
    row_cdf: Float[Array, " H"]  # marginal CDF over rows (last entry 1)
    col_cdf: Float[Array, "H W"]  # CDF within each row (last entry 1 where the row has mass)
    texel_pdf: Float[Array, "H W"]  # pdf per steradian of any direction in the texel
    rotation: Float[Array, "3 3"]  # d_world = rotation @ d_map
    material: Int[Array, ""]  # row of the material table whose emission scales the map
    integral: Float[Array, " 3"]  # integral of the texture over the sphere (W sr^-1 m^-2 sr)
    scene_radius: Float[Array, ""]  # bounding-sphere radius of the scene, for the light's power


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
    light_tris: Array  # (NT,) int32 triangles whose material emits (positive area)
    env: DeviceEnvironment | None  # the environment light, or None
