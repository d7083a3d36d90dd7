"""The false-colour picture of one comparison: both mean images, per-pixel z, per-tile z."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.png import linear_to_srgb8, write_figure_png
from .compare import Comparison, pixel_z


def _signed_worst(z: np.ndarray) -> np.ndarray:
    """(ty, tx, 3) -> (ty, tx): each tile's z of largest magnitude over the channels, signed."""
    idx = np.argmax(np.abs(z), axis=-1)
    return np.take_along_axis(z, idx[..., None], axis=-1)[..., 0]


def write_comparison_png(path: str | Path, a: np.ndarray, b: np.ndarray, cmp: Comparison, title: str,
                         names: tuple[str, str] = ("glasspt", "Mitsuba 3")) -> None:
    """Write ``path`` (atomically): mean of replicates ``a`` and ``b`` (K, H, W, 3), the pixel z of
    their channel mean (red: A brighter), and each tile's worst z against the Bonferroni
    threshold (tiles beyond it are outlined)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    zt = cmp.z_threshold
    fig, ax = plt.subplots(1, 4, figsize=(13, 3.6), constrained_layout=True)
    for k, (img, name) in enumerate([(a, names[0]), (b, names[1])]):
        ax[k].imshow(linear_to_srgb8(np.asarray(img).mean(axis=0)))
        ax[k].set_title(name)
    im = ax[2].imshow(np.clip(pixel_z(a, b), -5, 5), cmap="RdBu_r", vmin=-5, vmax=5)
    ax[2].set_title("pixel z (channel mean)")
    fig.colorbar(im, ax=ax[2], shrink=0.8)
    worst = _signed_worst(cmp.z)
    im = ax[3].imshow(np.clip(worst, -1.5 * zt, 1.5 * zt), cmap="RdBu_r", vmin=-1.5 * zt, vmax=1.5 * zt)
    for ty, tx in {(int(f[0]), int(f[1])) for f in cmp.failing}:
        ax[3].add_patch(plt.Rectangle((tx - 0.5, ty - 0.5), 1, 1, fill=False, ec="k", lw=2))
    ax[3].set_title(f"tile z (worst channel), |z| > {zt:.2f} boxed")
    fig.colorbar(im, ax=ax[3], shrink=0.8)
    for x in ax:
        x.set_xticks([])
        x.set_yticks([])
    verdict = "agree" if cmp.agrees else f"{len(cmp.failing)} tile-channels disagree"
    fig.suptitle(f"{title}: {verdict}; max |z| {cmp.max_abs_z:.2f}, relMSE {cmp.rel_mse:.4g} "
                 f"(noise alone {cmp.rel_mse_noise:.4g})")
    write_figure_png(path, fig)
    plt.close(fig)
