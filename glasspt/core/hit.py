"""The closest hit of one ray, as the integrator and the lights exchange it.

The intersection routine that produces it is :func:`glasspt.integrator.intersect.closest_hit`.
"""

from __future__ import annotations

from typing import NamedTuple

from jax import Array

__all__ = ["NONE", "QUAD", "SPHERE", "TRIANGLE", "Hit"]

# Which kind of primitive a hit is on (``Hit.kind``).
NONE, SPHERE, QUAD, TRIANGLE = 0, 1, 2, 3


class Hit(NamedTuple):
    t: Array  # () distance along the unit ray direction, inf on a miss
    p: Array  # (3,) hit point
    ng: Array  # (3,) outward geometric normal (not flipped toward the ray)
    ns: Array  # (3,) outward shading normal
    material: Array  # () int32 material index (0 on a miss)
    kind: Array  # () int32: NONE, SPHERE, QUAD or TRIANGLE
    prim: Array  # () int32 primitive index within its kind (-1 on a miss)

    @property
    def found(self) -> Array:
        return self.kind != NONE
