"""The checks every image writer makes before it writes: an ``(H, W, 3)`` numeric array."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from glasspt.errors import ImageError


def rgb_to_write(path: Path, rgb: np.ndarray, finite: bool = True) -> np.ndarray:
    """``rgb`` as an array after checking it can be written to ``path``: shape ``(H, W, 3)`` with
    H, W >= 1, a numeric dtype, and (with ``finite``) no NaN or Inf. Raises :class:`ImageError`
    naming ``path`` otherwise."""
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ImageError(str(path), f"image to write must have shape (H, W, 3) (got {a.shape})")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ImageError(str(path), f"image to write must be numeric (got dtype {a.dtype})")
    if finite and not np.all(np.isfinite(a)):
        raise ImageError(str(path), f"image to write has {int(np.count_nonzero(~np.isfinite(a)))} NaN/Inf values")
    return a
