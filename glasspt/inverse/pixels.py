"""The fitted pixels: which they are, their target and weights, and the draws of them a render
takes (all of them, or a stratified subset of a fixed size, padded with zero-weight pixels)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def fitted_pixels(renderer, params: list, roi_threshold: float = 0.5, pilot_spp: int = 32,
                  seed: int = 0) -> np.ndarray:
    """(K,) flat ids y * W + x of the pixels where at least ``roi_threshold`` of ``pilot_spp``
    pilot paths (seed ``seed``) touch a material of ``params`` (any material index)."""
    frac = renderer.touch_fraction(sorted({p.index for p in params}), pilot_spp, seed=seed)
    return np.flatnonzero(frac.reshape(-1) >= roi_threshold)


@dataclass
class PixelData:
    """The K fitted pixels of a fit: ``ids`` (K,) flat ids in raster order (``v * npix + y * W
    + x`` for pixel (x, y) of view v), ``target`` (K, C), ``w`` (K, C) the square roots of the
    residual weights (mask times inverse variance) and ``target_var`` (K, C) the target's own
    noise variance where it is known (a noise model of the camera), else None."""

    ids: np.ndarray
    target: np.ndarray
    w: np.ndarray
    target_var: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(self.ids.size)

    def with_weights(self, noise_weights: np.ndarray) -> PixelData:
        """A copy whose weights are multiplied by ``noise_weights`` (K, C) (the squared weights)."""
        return PixelData(self.ids, self.target, self.w * np.sqrt(noise_weights).astype(np.float32), self.target_var)


def draw(positions: np.ndarray, size: int, rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
    """``size`` entries of ``positions`` (raster-ordered indices into a PixelData) and a (size,)
    validity mask: all of them (padded with the first, invalid, when fewer), or with ``rng``
    and more of them than ``size``, one drawn uniformly from each of ``size`` equal strata of
    consecutive positions (so the draw covers the object evenly, and each pixel has
    probability size / len(positions) of being in it, up to the strata's rounding)."""
    n = positions.size
    if n <= size or rng is None:
        take = np.resize(positions, size) if n >= size else np.concatenate(
            [positions, np.full(size - n, positions[0])])
        return take[:size], np.arange(size) < n
    edges = np.floor(np.arange(size + 1) * n / size).astype(np.int64)
    pick = edges[:-1] + np.floor(rng.random(size) * (edges[1:] - edges[:-1])).astype(np.int64)
    return positions[pick], np.ones(size, bool)
