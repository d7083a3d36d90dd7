"""The lowest layer of the renderer proper: the device-side types that the integrator, the lights
and the parameter maps all read, with no code that depends on any of them.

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
from .hit import NONE, QUAD, SPHERE, TRIANGLE, Hit

__all__ = ["NONE", "QUAD", "SPHERE", "TRIANGLE", "DeviceEnvironment", "DeviceGeometry", "DeviceMaterials", "Hit"]
