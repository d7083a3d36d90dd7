"""The coordinates a fit solves in, and the map back to physical material values.

Each entry is mapped to an internal coordinate in which the render is close to linear:

- ``Kt`` (per channel) to the absorption coefficient ``sigma = -log Kt`` per scene unit: light
  through a chord of length t keeps ``exp(-sigma t)``, close to linear in sigma over the range
  a fit moves, and as steep at Kt = 1 (sigma = 0) as anywhere. (A sigmoid of Kt, the earlier
  map, has slope Kt (1 - Kt): it flattens the loss exactly where clear glass lives.)
- ``alpha`` (a lobe's sharpness, positive, over decades) to ``log alpha``;
- ``gain`` (a view's per-channel radiometric gain, exposure times white balance: the model
  image is gain times the render) to ``log gain``: a relative change, the same step at any
  exposure;
- ``ior``, ``Kd``, ``Ks`` and ``emission`` stay as they are.

A solver step may leave an entry's range; the map reflects it back in (``u`` beyond an end
``b`` means ``2 b - u``), which is smooth away from the ends, keeps the loss's slope (d theta /
d u = +-1, not a sigmoid's 0) and costs nothing at an interior solution. Each entry also has a
``scale`` (a typical size of a useful step, in internal units): the solver works on u / scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jax import Array

SIGMA_MAX = 30.0  # internal upper end for Kt = 0 (exp(-30) per scene unit: opaque)
LOG_MIN = math.log(1e-4)  # internal lower end of a log field at 0 (alpha = 0)
STEP_SCALE = {"ior": 0.05, "Kt": 0.5, "Kd": 0.1, "Ks": 0.1, "alpha": 0.5, "emission": 0.5, "gain": 0.2}
LOG_FIELDS = ("alpha", "gain")  # fields solved in log: positive, over decades


def _to_internal(field: str, x: np.ndarray) -> np.ndarray:
    if field == "Kt":
        return -np.log(np.maximum(x, math.exp(-SIGMA_MAX)))
    if field in LOG_FIELDS:
        return np.log(np.maximum(x, math.exp(LOG_MIN)))
    return np.asarray(x, np.float64)


@dataclass(frozen=True)
class Coordinates:
    """Internal coordinates of a parameter vector whose entries are of ``fields`` (one per
    entry) with physical ranges ``[lo, hi]`` (``hi`` may be inf)."""

    fields: tuple[str, ...]
    lo: np.ndarray
    hi: np.ndarray

    @property
    def u_lo(self) -> np.ndarray:
        """Internal lower end of each entry (Kt's reverses: its upper end is sigma's lower)."""
        return np.array([_to_internal(f, h if f == "Kt" else lo_)
                         for f, lo_, h in zip(self.fields, self.lo, self.hi, strict=True)], np.float64)

    @property
    def u_hi(self) -> np.ndarray:
        return np.array([_to_internal(f, lo_ if f == "Kt" else h)
                         for f, lo_, h in zip(self.fields, self.lo, self.hi, strict=True)], np.float64)

    @property
    def scale(self) -> np.ndarray:
        return np.array([STEP_SCALE[f] for f in self.fields], np.float64)

    def to_internal(self, theta: np.ndarray) -> np.ndarray:
        """(P,) internal coordinates of physical values inside their ranges."""
        return np.array([_to_internal(f, x) for f, x in zip(self.fields, np.asarray(theta, np.float64),
                                                                  strict=True)])

    def fold(self, u: Array) -> tuple[Array, Array]:
        """``u`` reflected into each entry's internal range, and d(folded)/du (+-1)."""
        a = jnp.asarray(self.u_lo, jnp.float32)
        b = jnp.asarray(self.u_hi, jnp.float32)
        finite = jnp.isfinite(b)
        width = jnp.where(finite, b - a, 1.0)
        t = jnp.mod(u - a, 2.0 * width)
        folded_box = a + width - jnp.abs(t - width)
        sign_box = jnp.where(t > width, -1.0, 1.0)
        folded = jnp.where(finite, folded_box, a + jnp.abs(u - a))
        sign = jnp.where(finite, sign_box, jnp.where(u >= a, 1.0, -1.0))
        return folded, sign

    def to_theta(self, u: Array) -> Array:
        """Physical values (P,) of internal coordinates (any real u; folded into range)."""
        v, _ = self.fold(u)
        return jnp.stack([self._physical(f, v[i]) for i, f in enumerate(self.fields)])

    def dtheta_du(self, u: Array) -> Array:
        """d theta / d u per entry (the map is elementwise)."""
        v, sign = self.fold(u)
        d = [(-jnp.exp(-v[i]) if f == "Kt" else jnp.exp(v[i]) if f in LOG_FIELDS else jnp.float32(1.0))
             for i, f in enumerate(self.fields)]
        return jnp.stack(d) * sign

    @staticmethod
    def _physical(field: str, v: Array) -> Array:
        if field == "Kt":
            return jnp.exp(-v)
        if field in LOG_FIELDS:
            return jnp.exp(v)
        return v
