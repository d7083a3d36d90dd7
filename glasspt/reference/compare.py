"""Statistical comparison of two renderers' images of one scene, from independent replicates.

Each renderer gives K independent images (different seeds) of the same scene. The image is cut
into square tiles; for every tile and colour channel the replicate tile means give a mean and
its standard error, and the two renderers' means are compared by Welch's t statistic

    z = (m_a - m_b) / sqrt(se_a^2 + se_b^2),   se = std over replicates / sqrt(K),

with Welch-Satterthwaite degrees of freedom. Under agreement each z follows Student's t, so a
two-sided p value follows per test; the family of (tiles x channels) tests is corrected by
Bonferroni: the comparison fails if any p < ``family_alpha / n_tests``, so that two renderers
that agree fail with probability at most ``family_alpha``. Replicate means of at least a few
hundred paths per tile are close to normal even when single paths are heavy-tailed; that is
why tiles are tested, not pixels.

The overall relative MSE, ``mean((a - b)^2 / (b^2 + 0.01))`` of the two mean images, is
reported with its expectation if the two differ only by noise (the same sum with the two
per-pixel variances of the mean in place of (a - b)^2): their ratio is ~1 for agreement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

REL_MSE_EPS = 0.01  # the usual relMSE regulariser, in linear radiance units


@dataclass
class Comparison:
    """Tile statistics of renderer A against renderer B (arrays (tiles_y, tiles_x, 3))."""

    tile: int
    mean_a: np.ndarray
    mean_b: np.ndarray
    se_a: np.ndarray
    se_b: np.ndarray
    z: np.ndarray
    p: np.ndarray
    family_alpha: float
    image_z: np.ndarray  # (3,) the same test on the whole-image mean, per channel
    rel_mse: float
    rel_mse_noise: float  # its expectation if A and B differ only by noise

    @property
    def n_tests(self) -> int:
        return int(self.z.size)

    @property
    def p_threshold(self) -> float:
        """Per-test p value below which a tile disagrees (Bonferroni)."""
        return self.family_alpha / self.n_tests

    @property
    def z_threshold(self) -> float:
        """|z| that p_threshold corresponds to for a normal statistic (Student's t with the
        tiles' own degrees of freedom sets a slightly higher one per tile)."""
        return float(stats.norm.isf(self.p_threshold / 2.0))

    @property
    def failing(self) -> np.ndarray:
        """(n, 3) indices (tile y, tile x, channel) of the tiles beyond the threshold."""
        return np.argwhere(self.p < self.p_threshold)

    @property
    def agrees(self) -> bool:
        return len(self.failing) == 0

    @property
    def detectable(self) -> float:
        """Median over tile-channels of the smallest relative difference the test would flag:
        z_threshold combined standard errors over the Mitsuba (B) tile mean."""
        se = np.sqrt(self.se_a**2 + self.se_b**2)
        ok = self.mean_b > 0
        return float(np.median(self.z_threshold * se[ok] / self.mean_b[ok])) if np.any(ok) else float("nan")

    @property
    def max_abs_z(self) -> float:
        return float(np.max(np.abs(self.z)))

    def summary(self) -> dict:
        return {
            "tile": self.tile,
            "tests": self.n_tests,
            "family_alpha": self.family_alpha,
            "z_threshold": round(self.z_threshold, 3),
            "max_abs_z": round(self.max_abs_z, 3),
            "failing_tiles": int(len(self.failing)),
            "detectable_relative": round(self.detectable, 5),
            "min_p_bonferroni": float(min(1.0, np.min(self.p) * self.n_tests)),
            "image_z": [round(float(x), 3) for x in self.image_z],
            "image_mean_a": [float(x) for x in self.mean_a.mean(axis=(0, 1))],
            "image_mean_b": [float(x) for x in self.mean_b.mean(axis=(0, 1))],
            "rel_mse": self.rel_mse,
            "rel_mse_noise": self.rel_mse_noise,
            "agrees": self.agrees,
        }


def _tiles(images: np.ndarray, tile: int) -> np.ndarray:
    """(K, H, W, 3) -> (K, H // tile, W // tile, 3) tile means."""
    k, h, w, c = images.shape
    return images.reshape(k, h // tile, tile, w // tile, tile, c).mean(axis=(2, 4))


def _welch(ra: np.ndarray, rb: np.ndarray) -> tuple[np.ndarray, ...]:
    """Means, standard errors, z and two-sided p of replicate arrays (K, ...) along axis 0."""
    ka, kb = ra.shape[0], rb.shape[0]
    ma, mb = ra.mean(axis=0), rb.mean(axis=0)
    va, vb = ra.var(axis=0, ddof=1) / ka, rb.var(axis=0, ddof=1) / kb
    v = va + vb
    diff = ma - mb
    # Both renderers exactly constant (e.g. a tile of background) and equal: no evidence.
    z = np.where(v > 0, diff / np.sqrt(np.where(v > 0, v, 1.0)), np.where(diff == 0, 0.0, np.inf))
    denom = va**2 / (ka - 1) + vb**2 / (kb - 1)
    dof = np.where(denom > 0, v**2 / np.where(denom > 0, denom, 1.0), ka + kb - 2)
    p = 2.0 * stats.t.sf(np.abs(z), dof)
    return ma, mb, np.sqrt(va), np.sqrt(vb), z, p


def compare_replicates(a: np.ndarray, b: np.ndarray, tile: int = 8, family_alpha: float = 0.01) -> Comparison:
    """Compare replicates ``a`` (Ka, H, W, 3) of renderer A with ``b`` (Kb, H, W, 3) of B.

    ``tile`` must divide H and W; Ka, Kb >= 2. ``family_alpha`` is the probability that two
    renderers that agree are reported as disagreeing anywhere (Bonferroni over tiles and
    channels).
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.ndim != 4 or a.shape[1:] != b.shape[1:] or a.shape[-1] != 3:
        raise ValueError(f"replicate stacks must be (K, H, W, 3) of one size, got {a.shape} and {b.shape}")
    if a.shape[0] < 2 or b.shape[0] < 2:
        raise ValueError("need at least 2 replicates of each renderer for a variance")
    h, w = a.shape[1:3]
    if h % tile or w % tile:
        raise ValueError(f"tile {tile} does not divide the image size {w}x{h}")
    ma, mb, sa, sb, z, p = _welch(_tiles(a, tile), _tiles(b, tile))
    _, _, _, _, image_z, _ = _welch(a.mean(axis=(1, 2)), b.mean(axis=(1, 2)))

    pa, pb = a.mean(axis=0), b.mean(axis=0)
    var_mean = a.var(axis=0, ddof=1) / a.shape[0] + b.var(axis=0, ddof=1) / b.shape[0]
    weight = 1.0 / (pb**2 + REL_MSE_EPS)
    rel_mse = float(np.mean((pa - pb) ** 2 * weight))
    rel_mse_noise = float(np.mean(var_mean * weight))
    return Comparison(tile, ma, mb, sa, sb, z, p, family_alpha, image_z, rel_mse, rel_mse_noise)


def pixel_z(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) per-pixel z of the luminance-like channel mean, for the false-colour picture."""
    la, lb = np.asarray(a, np.float64).mean(axis=-1), np.asarray(b, np.float64).mean(axis=-1)
    v = la.var(axis=0, ddof=1) / la.shape[0] + lb.var(axis=0, ddof=1) / lb.shape[0]
    d = la.mean(axis=0) - lb.mean(axis=0)
    return np.where(v > 0, d / np.sqrt(np.where(v > 0, v, 1.0)), 0.0)
