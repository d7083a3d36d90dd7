"""Named random streams of a fit: every render's seed comes from (the fit's seed, a stream, an
index), never from an offset added to another seed.

A seed is ``fold_in(fold_in(key(fit_seed), stream), index)`` (JAX's counter-based threefry),
reduced to the uint32 the renderer's per-path hash takes. Distinct (stream, index) pairs give
independent renders; the same pair gives the same render (common random numbers).
"""

from __future__ import annotations

import enum

import jax
import numpy as np


class Stream(enum.IntEnum):
    """What a seed is for. The values are part of every fit's reproducibility: do not renumber."""

    PILOT = 1  # the pilot paths that choose the fitted pixels
    SCAN_A = 2  # the global step's first render at each level and spp round (common to all candidates)
    SCAN_B = 3  # its second, independent render
    WEIGHTS = 4  # the renders that estimate each pixel's variance (inverse-variance weights)
    RESIDUAL = 5  # a loop step's residual render
    JACOBIAN = 6  # a loop step's Jacobian render (forward mode and the first difference of ior)
    JACOBIAN_2 = 7  # the second, independent difference of a difference column
    SUBSET = 8  # a loop step's choice of pixels
    CHECK = 9  # the check render at the solution and the fitted film
    SCAN_PIXELS = 10  # the global step's draw of pixels, when an object covers more than a render takes
    GAIN_START = 11  # the two renders (index 0, 1) that give the views' gains their least-squares start
    GAIN_CONTEXT = 12  # the draw of each view's context pixels for its gain


def seed_of(fit_seed: int, stream: Stream, index: int = 0) -> int:
    """The uint32 seed of render ``index`` of ``stream`` in the fit seeded ``fit_seed``."""
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(int(fit_seed)), int(stream)), int(index))
    return int(np.asarray(jax.random.bits(key, (), dtype=np.uint32)))


def rng_of(fit_seed: int, stream: Stream, index: int = 0) -> np.random.Generator:
    """A NumPy generator for host-side choices (pixel subsets) of the same named stream."""
    return np.random.default_rng([int(fit_seed), int(stream), int(index)])
