"""Physical ranges of the fitted parameters, and the smooth maps that keep a solver inside them.

The solver works on an unconstrained vector z; each entry's physical value is

- ``lo + (hi - lo) * sigmoid(z)`` for a bounded range (lo, hi): ior (default (1, 3)), Kt, Kd and
  Ks ((0, 1) per channel);
- ``lo + exp(z)`` for a range (lo, inf): alpha and emission (lo = 0).

No step in z can leave the range. Kt = 1 exactly (no absorption) is the open end of the range: a
value within 1e-6 of an end is moved inside by that much before it is mapped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

DEFAULT_RANGES: dict[str, tuple[float, float]] = {
    "ior": (1.0, 3.0),
    "Kt": (0.0, 1.0),
    "Kd": (0.0, 1.0),
    "Ks": (0.0, 1.0),
    "alpha": (0.0, math.inf),
    "emission": (0.0, math.inf),
}
_EDGE = 1e-6


@dataclass(frozen=True)
class Bounds:
    """Per-entry ranges (P,) of a parameter vector: ``lo`` and ``hi`` (``inf`` for no upper end)."""

    lo: np.ndarray
    hi: np.ndarray

    @property
    def bounded(self) -> np.ndarray:
        return np.isfinite(self.hi)

    def contains(self, theta: np.ndarray) -> np.ndarray:
        """Which entries lie in their closed range [lo, hi]."""
        t = np.asarray(theta, np.float64)
        return (t >= self.lo) & (t <= self.hi)

    def to_z(self, theta: np.ndarray) -> np.ndarray:
        """Unconstrained z of physical values (each inside its closed range)."""
        t = np.asarray(theta, np.float64)
        width = np.where(self.bounded, self.hi - self.lo, 1.0)
        frac = np.clip((t - self.lo) / width, _EDGE, 1.0 - _EDGE)
        z_bounded = np.log(frac) - np.log1p(-frac)
        z_open = np.log(np.maximum(t - self.lo, _EDGE))
        return np.where(self.bounded, z_bounded, z_open).astype(np.float32)

    def to_theta(self, z: Array) -> Array:
        """Physical values of z (differentiable)."""
        lo = jnp.asarray(self.lo, jnp.float32)
        width = jnp.asarray(np.where(self.bounded, self.hi - self.lo, 1.0), jnp.float32)
        return jnp.where(jnp.asarray(self.bounded), lo + width * jax.nn.sigmoid(z), lo + jnp.exp(z))

    def dtheta_dz(self, z: Array) -> Array:
        """d theta / d z per entry (the map is elementwise)."""
        width = jnp.asarray(np.where(self.bounded, self.hi - self.lo, 1.0), jnp.float32)
        sig = jax.nn.sigmoid(z)
        return jnp.where(jnp.asarray(self.bounded), width * sig * (1.0 - sig), jnp.exp(z))


def bounds_for(fields: list[str], overrides: dict[int, tuple[float, float]] | None = None) -> Bounds:
    """Bounds of a vector whose entries are of the given fields (one per entry), with ``overrides``
    by entry index."""
    lo = np.array([DEFAULT_RANGES[f][0] for f in fields], np.float64)
    hi = np.array([DEFAULT_RANGES[f][1] for f in fields], np.float64)
    for i, (a, b) in (overrides or {}).items():
        lo[i], hi[i] = a, b
    return Bounds(lo, hi)
