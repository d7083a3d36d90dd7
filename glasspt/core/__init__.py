"""The lowest layer of the renderer proper: the device-side types that the integrator, the lights
and the parameter maps all read, and the table of material parameters that every layer reads,
with no code that depends on any of them.

- :mod:`.fields`: the material parameters (Kd, Ks, alpha, Kt, ior, emission) in one table,
  :data:`MATERIAL_TABLE`: shape, scene-file default and range, fit range; ``MATERIAL_FIELDS``,
  ``COLOUR_FIELDS`` and ``SCALAR_FIELDS`` are derived from it;
- :mod:`.arrays`: a scene as device arrays (``DeviceMaterials``, ``DeviceGeometry``,
  ``DeviceEnvironment``); they are built from a :class:`glasspt.scene.Scene` by
  :mod:`glasspt.integrator.device_scene`;
- :mod:`.hit`: the closest hit of a ray (``Hit``) and the primitive kinds ``NONE``, ``SPHERE``,
  ``QUAD``, ``TRIANGLE``; the intersection itself is :func:`glasspt.integrator.intersect.closest_hit`.

Packages import only downward (``tests/test_layers.py`` checks that there is no cycle):
``core`` imports no other part of glasspt; ``lights`` imports ``core``; ``integrator`` imports
``lights`` and ``core``.
"""

from .arrays import DeviceEnvironment, DeviceGeometry, DeviceMaterials
from .fields import COLOUR_FIELDS, MATERIAL_FIELDS, MATERIAL_TABLE, SCALAR_FIELDS, MaterialField
from .hit import NONE, QUAD, SPHERE, TRIANGLE, Hit

__all__ = [
    "COLOUR_FIELDS", "MATERIAL_FIELDS", "MATERIAL_TABLE", "NONE", "QUAD", "SCALAR_FIELDS", "SPHERE", "TRIANGLE",
    "DeviceEnvironment", "DeviceGeometry", "DeviceMaterials", "Hit", "MaterialField",
]
