"""Inverse-variance pixel weights: weighted least squares for render noise that varies by pixel.

A render of glass is far noisier in some pixels (the light's reflection, caustics, the room
seen through the glass) than in others; weighting each residual by the inverse of its variance
(generalised least squares) is the efficient choice. The variance of each fitted pixel and
channel is the sample variance of ``renders`` independent renders (the WEIGHTS stream) at the
loop's start, so the weights do not depend on the noise of the residuals they weight and the
sandwich errors stay valid for them. The target's own noise is added where the fit is given a
model of it (``PixelData.target_var``, e.g. a camera's Poisson-Gaussian noise): a residual's
variance is then the render's at the loop's spp plus the target's. Without one it is not seen:
for a target rendered by the same tracer its variance is proportional to the model's and the
weights are still the efficient ones; for any other target they remain valid, only less
efficient.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..mathutil import luminance
from .pixels import PixelData
from .problem import PixelModel
from .seeds import Stream, seed_of

FLOOR_FRACTION = 0.05  # variance floor, as a fraction of the mean variance over the fitted entries


def render_all(model: PixelModel, ids: np.ndarray, theta: np.ndarray, seed: int, spp: int) -> np.ndarray:
    """(K, 3) render of the pixels ``ids`` at ``theta``, ``model.pixels`` at a time."""
    select = model.select_table(theta)
    m = model.pixels
    out = np.zeros((ids.size, 3), np.float32)
    for a in range(0, ids.size, m):
        block = ids[a:a + m]
        padded = np.concatenate([block, np.full(m - block.size, block[0])]) if block.size < m else block
        out[a:a + block.size] = model.image(theta, select, padded, seed, spp)[:block.size]
    return out


def noise_weights(model: PixelModel, data: PixelData, theta: np.ndarray, fit_seed: int, renders: int,
                  spp: int, loop_spp: int | None = None) -> np.ndarray:
    """(K, C) weights proportional to 1 / variance of each fitted pixel's residual at ``theta``
    (its render's variance at ``loop_spp``, from renders at ``spp``, plus the target's
    ``data.target_var`` when given), normalised to mean 1. Each entry's variance has a relative error of about
    sqrt(2 / (renders - 1)) (37% at 16), which costs little efficiency; a floor of
    ``FLOOR_FRACTION`` of the mean variance keeps a pixel whose paths happened to agree (or
    that is black) from taking all the weight."""
    stack = np.stack([render_all(model, data.ids, theta, seed_of(fit_seed, Stream.WEIGHTS, i), spp)
                      for i in range(renders)])
    if data.target.shape[-1] == 1:
        stack = np.asarray(luminance(jnp.asarray(stack)))[..., None]
    var = stack.astype(np.float64).var(axis=0, ddof=1)
    if data.target_var is not None:
        var = var * spp / (loop_spp or spp) + data.target_var
    floor = FLOOR_FRACTION * float(var.mean()) if var.mean() > 0 else 1.0
    w = 1.0 / (var + floor)
    return (w / w.mean()).astype(np.float32)
