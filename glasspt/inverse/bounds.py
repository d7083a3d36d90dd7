"""Physical ranges of the fitted parameters (per field; ``--range`` narrows them per entry)."""

from __future__ import annotations

import math

import numpy as np

DEFAULT_RANGES: dict[str, tuple[float, float]] = {
    "ior": (1.0, 3.0),
    "Kt": (0.0, 1.0),
    "Kd": (0.0, 1.0),
    "Ks": (0.0, 1.0),
    "alpha": (0.0, math.inf),
    "emission": (0.0, math.inf),
}


def ranges_for(fields: list[str], overrides: dict[int, tuple[float, float]] | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (P,) of a vector whose entries are of ``fields``, with ``overrides`` by entry."""
    lo = np.array([DEFAULT_RANGES[f][0] for f in fields], np.float64)
    hi = np.array([DEFAULT_RANGES[f][1] for f in fields], np.float64)
    for i, (a, b) in (overrides or {}).items():
        lo[i], hi[i] = a, b
    return lo, hi
