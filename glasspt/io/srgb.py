"""The sRGB transfer function of IEC 61966-2-1:1999, both ways, in one place.

The PNG writers (:mod:`.png`) encode with :func:`srgb_encode`; a photographed target's integer
codes are decoded with :func:`srgb_decode` (:mod:`glasspt.inverse.inputs`). The curve is the
standard's piecewise one: linear with slope 12.92 below the knee, ``1.055 x^(1/2.4) - 0.055``
above it. The knee is 0.0031308 on the linear side and 0.04045 on the encoded side (the
standard's own pair; the two pieces meet there to within 1e-7, not exactly, so the decode's knee
is not computed from the encode's). Both functions extend the curve oddly to negative values,
``f(-x) = -f(x)``, and by the same power law above 1, so they are defined on every finite value;
the callers clip where an image format needs [0, 1].
"""

from __future__ import annotations

import numpy as np

__all__ = ["SRGB_DECODE_KNEE", "SRGB_ENCODE_KNEE", "srgb_decode", "srgb_encode"]

SRGB_SLOPE = 12.92  # the linear segment's slope
SRGB_OFFSET = 0.055  # the power segment: (1 + a) x^(1/gamma) - a
SRGB_GAMMA = 2.4
SRGB_ENCODE_KNEE = 0.0031308  # linear value where the power segment starts
SRGB_DECODE_KNEE = 0.04045  # encoded value where the power segment starts


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear light to sRGB-encoded values (float64; [0, 1] to [0, 1])."""
    x = np.asarray(linear, dtype=np.float64)
    a = np.abs(x)
    s = np.where(a <= SRGB_ENCODE_KNEE, SRGB_SLOPE * a,
                 (1.0 + SRGB_OFFSET) * np.power(a, 1.0 / SRGB_GAMMA) - SRGB_OFFSET)
    return np.copysign(s, x)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded values to linear light (float64; [0, 1] to [0, 1]): the inverse of
    :func:`srgb_encode`."""
    v = np.asarray(encoded, dtype=np.float64)
    a = np.abs(v)
    x = np.where(a <= SRGB_DECODE_KNEE, a / SRGB_SLOPE,
                 np.power((a + SRGB_OFFSET) / (1.0 + SRGB_OFFSET), SRGB_GAMMA))
    return np.copysign(x, v)
