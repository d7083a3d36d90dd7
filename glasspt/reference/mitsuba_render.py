"""Rendering glasspt scenes with Mitsuba 3 (optional: ``pip install -e '.[reference]'``).

Two CPU variants are used: ``scalar_rgb`` (no run-time dependency) and ``llvm_ad_rgb`` (vectorised
by Dr.Jit's LLVM back end, which needs a libLLVM at run time: LLVM 15 aborts on the first render,
Debian's ``libllvm19`` works). :func:`use_variant` points Dr.Jit at a libLLVM 19 when one is
installed in the usual place and ``DRJIT_LIBLLVM_PATH`` is not set.
"""

from __future__ import annotations

import glob
import os
import time
from dataclasses import dataclass

import numpy as np

from ..errors import GlassptError
from ..scene.types import Scene
from .mitsuba_scene import mitsuba_scene_dict

VARIANTS = ("scalar_rgb", "llvm_ad_rgb")
_LLVM19_GLOBS = ("/usr/lib/x86_64-linux-gnu/libLLVM-19.so*", "/usr/lib/llvm-19/lib/libLLVM*.so*",
                 "/usr/lib/aarch64-linux-gnu/libLLVM-19.so*")


def llvm19_path() -> str | None:
    """A libLLVM 19 shared library on this machine, or None."""
    for pattern in _LLVM19_GLOBS:
        hits = sorted(glob.glob(pattern))
        if hits:
            return hits[0]
    return None


def use_variant(variant: str):
    """Import Mitsuba, set ``variant`` and return the ``mitsuba`` module.

    Raises :class:`GlassptError` (one line) when Mitsuba is not installed or the variant cannot
    start (for ``llvm_ad_rgb``: no usable libLLVM).
    """
    if variant not in VARIANTS:
        raise GlassptError(f"reference: unknown Mitsuba variant {variant!r} (use one of {', '.join(VARIANTS)})")
    if variant.startswith("llvm") and "DRJIT_LIBLLVM_PATH" not in os.environ:
        path = llvm19_path()
        if path is not None:
            os.environ["DRJIT_LIBLLVM_PATH"] = path
    try:
        import mitsuba as mi
    except ImportError as e:
        raise GlassptError("reference: Mitsuba 3 is not installed (pip install -e '.[reference]')") from e
    try:
        mi.set_variant(variant)
    except Exception as e:  # Dr.Jit reports a missing LLVM as a generic exception
        raise GlassptError(f"reference: Mitsuba variant {variant} does not start: {e}".splitlines()[0]) from e
    return mi


@dataclass
class Replicates:
    """Independent renders of one scene: ``images`` (K, H, W, 3) float32 linear RGB, each the
    mean of ``spp`` samples per pixel, and the render time (s) of each."""

    images: np.ndarray
    spp: int
    seconds: list[float]

    @property
    def samples_per_s(self) -> float:
        """Camera paths per second over all replicates."""
        k, h, w, _ = self.images.shape
        return k * h * w * self.spp / sum(self.seconds)


@dataclass
class MitsubaRender(Replicates):
    """Mitsuba's replicates (load excluded from the times; the first may include its JIT)."""

    variant: str = ""


def render_mitsuba(
    scene: Scene,
    spp: int,
    replicates: int = 1,
    *,
    variant: str = "scalar_rgb",
    width: int | None = None,
    height: int | None = None,
    max_depth: int | None = None,
    aligned: bool = True,
    smooth_dielectric: bool = False,
    first_seed: int = 0,
) -> MitsubaRender:
    """Render ``replicates`` independent images (seeds ``first_seed``, ``first_seed + 1``, ...)
    of ``scene`` in Mitsuba, at ``spp`` samples per pixel each. The other arguments are those
    of :func:`glasspt.reference.mitsuba_scene.mitsuba_scene_dict`."""
    mi = use_variant(variant)
    d = mitsuba_scene_dict(scene, width=width, height=height, max_depth=max_depth, aligned=aligned,
                           smooth_dielectric=smooth_dielectric)
    ms = mi.load_dict(d, optimize=False)
    imgs, secs = [], []
    for k in range(replicates):
        t0 = time.perf_counter()
        img = np.array(mi.render(ms, seed=first_seed + k, spp=spp), np.float32)
        secs.append(time.perf_counter() - t0)
        imgs.append(img[..., :3])
    return MitsubaRender(np.stack(imgs), spp, secs, variant)
