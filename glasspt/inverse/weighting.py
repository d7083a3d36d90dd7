"""Inverse-variance pixel weights: weighted least squares for render noise that varies by pixel.

A render of glass is far noisier in some pixels (the light's reflection, caustics, the room
seen through the glass) than in others. Plain least squares lets those pixels dominate the
estimate's error; weighting each residual by the inverse of its variance (generalised least
squares) is the efficient choice. On scene1's red sphere it divides the least standard error
of Kt[0] by about 1.8 at equal spp (``experiments/fit_information.py``).

The variance of each fitted pixel and channel is estimated from ``n_seeds`` independent renders
at the given parameters, with seeds unrelated to the solve's, so the weights do not depend on
the noise of the residuals they weight (they are fixed numbers for the solve, and the sandwich
standard errors of :mod:`glasspt.inverse.solver` stay valid for them). The target's own noise
is not seen: for a target rendered by the same tracer its variance is proportional to the
model's and the weights are still the efficient ones; for any other target they remain valid,
only less efficient.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..mathutil import luminance
from .problem import FitProblem

WEIGHT_SEED_BASE = 7_777_777  # far from the solve's seeds (seed, seed + 1, seed + 1_000_003)
FLOOR_FRACTION = 0.05  # variance floor, as a fraction of the mean variance over the fitted entries


def noise_weights(problem: FitProblem, theta: np.ndarray, n_seeds: int = 16) -> np.ndarray:
    """(K, C) weights proportional to 1 / variance of each fitted pixel's render at ``theta``,
    normalised to mean 1.

    The variance is the sample variance over ``n_seeds`` renders at ``problem.spp``; each
    entry's estimate has a relative error of about sqrt(2 / (n_seeds - 1)) (37% at 16), which
    costs little efficiency. A floor of ``FLOOR_FRACTION`` of the mean variance keeps a pixel
    whose paths happened to agree (or that is black) from taking all the weight.
    """
    th = jnp.asarray(theta, jnp.float32)
    renders = np.stack([np.asarray(problem.image(th, seed=WEIGHT_SEED_BASE + i)) for i in range(n_seeds)])
    c = problem.target.pixels.shape[-1]
    if c == 1 and renders.shape[-1] == 3:
        renders = np.asarray(luminance(jnp.asarray(renders)))[..., None]
    var = renders.astype(np.float64).var(axis=0, ddof=1)
    floor = FLOOR_FRACTION * float(var.mean()) if var.mean() > 0 else 1.0
    w = 1.0 / (var + floor)
    return (w / w.mean()).astype(np.float32)
