"""Physical ranges of the fitted parameters (per field; ``--range`` narrows them per entry)."""

from __future__ import annotations

import numpy as np

from ..core.fields import MATERIAL_TABLE

GAIN_RANGE = (1e-3, 1e3)
"""A view's gain (exposure times white balance): ten stops either way of the render's scale
cover every exposure a photograph of a lit scene takes (the loop solves in log gain)."""

DEFAULT_RANGES: dict[str, tuple[float, float]] = {f.name: f.fit_range for f in MATERIAL_TABLE} | {"gain": GAIN_RANGE}
"""Each field's fit range, from its row of :data:`glasspt.core.fields.MATERIAL_TABLE` (with the
reason), and the views' gains."""


def ranges_for(fields: list[str], overrides: dict[int, tuple[float, float]] | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (P,) of a vector whose entries are of ``fields``, with ``overrides`` by entry."""
    lo = np.array([DEFAULT_RANGES[f][0] for f in fields], np.float64)
    hi = np.array([DEFAULT_RANGES[f][1] for f in fields], np.float64)
    for i, (a, b) in (overrides or {}).items():
        lo[i], hi[i] = a, b
    return lo, hi
